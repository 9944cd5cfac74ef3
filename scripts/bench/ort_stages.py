#!/usr/bin/env python3
"""Per-stage medians of the compact expert's trunk (torchvision resnet18 + avgpool,
1x3x120x160) in ONNX Runtime, from its node profile, on N threads: the ORT column of the
per-stage table next to `cargo bench --bench expert`'s `stage` lines.

    /work/venv-torch/bin/python scripts/bench/ort_stages.py [--threads 2] [--iters 100]

Prints `stage ort <name> <ms>` for stem (conv1 + maxpool), layer1..4 and heads (pool), and
the total of the node times (less than the wall time of a run: no session overhead).
"""
import argparse
import collections
import json
import os
import statistics
import sys
import tempfile


def stage(node):
    for l in range(1, 5):
        if f"layer{l}" in node:
            return f"layer{l}"
    if "conv1" in node or "maxpool" in node or "relu" in node.lower():
        return "stem"
    return "heads"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=20)
    args = ap.parse_args()
    import onnxruntime as ort
    import torch
    import torchvision

    torch.manual_seed(0)
    model = torchvision.models.resnet18()
    model.fc = torch.nn.Identity()
    model.eval()
    x = torch.randn(1, 3, 120, 160)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "resnet18.onnx")
        with torch.no_grad():
            torch.onnx.export(model, (x,), path, input_names=["input"], output_names=["pooled"],
                              opset_version=17, dynamo=False)
        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        feed = {"input": x.numpy()}
        warm = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        for _ in range(args.warmup):
            warm.run(None, feed)
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(d, "prof")
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        for _ in range(args.warmup):
            sess.run(None, feed)
        for _ in range(args.iters):
            sess.run(None, feed)
        prof = sess.end_profiling()
        events = json.load(open(prof))
    # Node events in run order; runs are separated by the model_run events.
    runs, cur = [], collections.defaultdict(float)
    for e in events:
        if e.get("cat") == "Session" and e.get("name") == "model_run":
            runs.append(cur)
            cur = collections.defaultdict(float)
        elif e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            cur[stage(e["name"])] += e["dur"] / 1e3
    runs = runs[-args.iters:]
    for name in ["stem", "layer1", "layer2", "layer3", "layer4", "heads"]:
        print(f"stage ort {name} {statistics.median(r[name] for r in runs):.3f}")
    print(f"stage ort total {statistics.median(sum(r.values()) for r in runs):.3f}")


if __name__ == "__main__":
    sys.exit(main())
