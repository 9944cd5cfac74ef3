"""The peer's split of the model (midmoe_peer.policy) against the reference's own encoder;
needs torch (scripts/test-torch.sh). The peer's pure parts are test_peer.py.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from midmoe_peer.policy import encode_with_embeds
from midmoe_ref import Policy, init_module, tiny


# -- the model's split ----------------------------------------------------------------------
def test_encode_with_embeds_is_encode_all_and_masking_is_zeros():
    torch.set_num_threads(1)
    cfg = tiny()
    p = Policy(cfg).eval()
    init_module(p)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (cfg.height, cfg.width, 3), dtype=np.uint8)
              for _ in range(cfg.n_cameras)]
    qpos = torch.zeros(1, cfg.qpos_dim)
    with torch.no_grad():
        pre = p.preprocess_frames(frames)
        cams = [x[None] for x in pre["cameras"]]
        exps = [x[None] for x in pre["experts"]]
        ref = p.encode_all(cams, exps, qpos)
        embeds = [r["embed"][0] for r in ref["expert"]]
        assert torch.equal(encode_with_embeds(p, cams, embeds, qpos), ref["M"])
        zeros = [torch.zeros(cfg.d_model)] * len(embeds)
        masked = encode_with_embeds(p, cams, [None] * len(embeds), qpos)
        assert torch.equal(masked, encode_with_embeds(p, cams, zeros, qpos))
        assert not torch.equal(masked, ref["M"])
        with pytest.raises(ValueError, match="expert embeddings"):
            encode_with_embeds(p, cams, embeds[:1], qpos)
