//! The policy's plans, split so that per-observation work runs once:
//!
//! - **observation** (once per observation): camera features → tokens (+ position and camera
//!   embeddings), the proprio token, expert tokens, the encoder, the fusion → M, and the
//!   cross-attention K and V of M for every decoder layer (outputs `kv.{l}.k`, `kv.{l}.v`);
//! - **denoise step** (once per DDIM step): noisy actions + the timestep's sinusoid + the
//!   cached K/V → the model output.
//!
//! Two more plans exist only to count work: the K/V projections alone, and an *uncached*
//! denoise step that takes M and projects K/V itself (what a step costs without caching).

use kernels::cpu::Activation;

use crate::config::{Fusion, ModelConfig};
use crate::plan::{Plan, TensorId};
use crate::resnet;
use crate::transformer::{BuildError, Net, WeightSource};
use crate::weights::WeightSet;

/// Where the observation plan's camera features come from.
#[derive(Clone, Copy)]
pub enum Cameras<'a> {
    /// Inputs `camera{i}.feature [C, h·w]` (a trunk's output computed elsewhere).
    Features,
    /// Inputs `camera{i}.image [3, H, W]` (preprocessed) through the trunks
    /// `cameras.{i}.trunk.*` of `ws`, built into the same plan.
    Trunks {
        /// The config whose camera and trunk sizes the trunks are built with.
        cfg: &'a ModelConfig,
        /// The weights holding the camera trunks.
        ws: &'a WeightSet,
    },
}

/// The shapes every plan of one config agrees on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// Token width (`d_model`).
    pub d: usize,
    /// Attention heads.
    pub heads: usize,
    /// Feed-forward hidden width.
    pub ffn: usize,
    /// Encoder layers.
    pub encoder_layers: usize,
    /// Decoder layers.
    pub decoder_layers: usize,
    /// Cameras.
    pub cameras: usize,
    /// Channels of a camera trunk's feature map.
    pub channels: usize,
    /// Tokens (feature-map positions) per camera.
    pub tokens_per_camera: usize,
    /// Experts (one token each).
    pub experts: usize,
    /// qpos values (= the action dimension for ALOHA).
    pub qpos: usize,
    /// Values per action.
    pub action: usize,
    /// Actions per chunk.
    pub chunk: usize,
    /// How the expert tokens reach the decoder.
    pub fusion: Fusion,
}

impl Dims {
    /// The dims of `cfg`.
    pub fn of(cfg: &ModelConfig) -> Self {
        let t = &cfg.transformer;
        Self {
            d: t.d_model,
            heads: t.heads,
            ffn: t.ffn,
            encoder_layers: t.encoder_layers,
            decoder_layers: t.decoder_layers,
            cameras: cfg.cameras.count,
            channels: cfg.trunk.out_channels(),
            tokens_per_camera: cfg.tokens_per_camera(),
            experts: cfg.experts.len(),
            qpos: cfg.action.dim,
            action: cfg.action.dim,
            chunk: cfg.action.chunk,
            fusion: cfg.fusion,
        }
    }

    /// Encoder input tokens: proprio + cameras (+ experts for `early`).
    pub fn encoder_tokens(&self) -> usize {
        let early = if self.fusion == Fusion::Early {
            self.experts
        } else {
            0
        };
        1 + self.cameras * self.tokens_per_camera + early
    }

    /// Rows of M, the decoder's cross-attention memory (every variant ends with the
    /// image memory plus one row per expert).
    pub fn memory_tokens(&self) -> usize {
        match self.fusion {
            Fusion::Early => self.encoder_tokens(),
            Fusion::Moe | Fusion::Concat => self.encoder_tokens() + self.experts,
        }
    }
}

/// Names of the plans' inputs and outputs.
pub mod io {
    /// Input `[qpos]`: the joint positions.
    pub const QPOS: &str = "qpos";
    /// Denoise-step input `[chunk, action]`: the current noisy sample.
    pub const NOISY: &str = "noisy_actions";
    /// Denoise-step input `[d]`: the timestep's sinusoidal embedding
    /// ([`timestep_sinusoid`](crate::transformer::timestep_sinusoid)).
    pub const SINUSOID: &str = "timestep_sinusoid";
    /// Denoise-step output `[chunk, action]`: ε, x₀ or v per the config's prediction type.
    pub const MODEL_OUTPUT: &str = "model_output";
    /// Observation output `[encoder tokens, d]`: the encoder's output.
    pub const MEMORY: &str = "memory";
    /// Observation output `[memory tokens, d]`: the decoder's cross-attention memory after fusion.
    pub const M: &str = "M";
    /// Observation input `[C, h·w]`: camera `i`'s trunk feature map.
    pub fn camera_feature(i: usize) -> String {
        format!("camera{i}.feature")
    }
    /// Observation input `[3, H, W]`: camera `i`'s preprocessed image (trunks in the plan).
    pub fn camera_image(i: usize) -> String {
        format!("camera{i}.image")
    }
    /// Observation input `[d]`: expert `j`'s embedding.
    pub fn expert_embed(j: usize) -> String {
        format!("expert{j}.embed")
    }
    /// Observation outputs `[memory tokens, d]`: decoder layer `l`'s cross-attention K and V of M.
    pub fn kv(l: usize) -> (String, String) {
        (format!("kv.{l}.k"), format!("kv.{l}.v"))
    }
}

/// The observation plan. Inputs: `qpos [qpos]`, the cameras per [`Cameras`], and
/// `expert{j}.embed [d]` (expert j's `embed` output). Outputs: the K/V
/// of M per decoder layer, plus `memory`, `M`, `encoder_input`, `expert_tokens`,
/// `proprio_token`, `camera{i}.tokens` and (moe) `fusion_z`, `fusion_f` for parity checks.
pub fn observation(
    dims: &Dims,
    w: &dyn WeightSource,
    cameras: Cameras<'_>,
) -> Result<Plan, BuildError> {
    let mut net = Net::new(w);
    let Dims {
        d,
        tokens_per_camera: hw,
        channels: c,
        ..
    } = *dims;

    let qpos = net.b.input(io::QPOS, &[dims.qpos]);
    let proprio = net.mlp("proprio", qpos, 1, dims.qpos, d, d)?;
    net.b.output("proprio_token", proprio);
    let mut tokens = vec![proprio];

    let pos = net.values("token_pos_embed", &[hw, d])?;
    let cam_embed = net.values("camera_embed", &[dims.cameras, d])?;
    for i in 0..dims.cameras {
        let f = match cameras {
            Cameras::Features => net.b.input(&io::camera_feature(i), &[c, hw]),
            Cameras::Trunks { cfg, ws } => {
                let (h, w) = (cfg.cameras.height, cfg.cameras.width);
                let image = net.b.input(&io::camera_image(i), &[3, h, w]);
                let prefix = format!("cameras.{i}.trunk.");
                resnet::build_trunk(&mut net.b, &cfg.trunk, ws, &prefix, image, h, w)?.feature
            }
        };
        let seq = net.transpose(&format!("cameras.{i}:seq"), f, c, hw)?;
        let proj = net.linear(
            &format!("cameras.{i}.input_proj"),
            seq,
            hw,
            c,
            d,
            Activation::None,
        )?;
        // token_pos_embed + camera_embed[i], folded into one table at build time.
        let table: Vec<f32> = pos
            .chunks_exact(d)
            .flat_map(|row| {
                row.iter()
                    .zip(&cam_embed[i * d..(i + 1) * d])
                    .map(|(p, e)| p + e)
            })
            .collect();
        let emb = net.derived(&format!("cameras.{i}:pos+camera_embed"), &[hw, d], &table)?;
        let tok = net.add(&format!("camera{i}.tokens"), proj, emb)?;
        net.b.output(&format!("camera{i}.tokens"), tok);
        tokens.push(tok);
    }

    // No experts (the plain diffusion-policy baseline): no expert tokens, M = memory.
    let e = if dims.experts == 0 {
        None
    } else {
        let embeds: Vec<TensorId> = (0..dims.experts)
            .map(|j| net.b.input(&io::expert_embed(j), &[d]))
            .collect();
        let raw = net.concat("experts:embeds", &embeds, d)?;
        let type_embed = net.weight("expert_type_embed", &[dims.experts, d])?;
        let e = net.add("expert_tokens", raw, type_embed)?;
        net.b.output("expert_tokens", e);
        if dims.fusion == Fusion::Early {
            tokens.push(e);
        }
        Some(e)
    };

    let rows = dims.encoder_tokens();
    let x = net.concat("encoder_input", &tokens, d)?;
    net.b.output("encoder_input", x);
    let memory = net.encoder(x, rows, d, dims.heads, dims.ffn, dims.encoder_layers)?;
    net.b.output(io::MEMORY, memory);

    let m = match (dims.fusion, e) {
        (_, None) => memory,
        (Fusion::Moe, Some(e)) => {
            let k = dims.experts;
            let z = net.self_attn_block("fusion", "norm1", e, k, d, dims.heads)?;
            let h = net.layer_norm("fusion.norm2", z, k, d)?;
            let a = net.attention("fusion.cross_attn", h, k, memory, rows, d, dims.heads)?;
            let f = net.add("fusion_f", z, a)?;
            net.b.output("fusion_z", z);
            net.b.output("fusion_f", f);
            net.concat(io::M, &[memory, f], d)?
        }
        (Fusion::Concat, Some(e)) => net.concat(io::M, &[memory, e], d)?,
        (Fusion::Early, Some(_)) => memory,
    };
    net.b.output(io::M, m);
    kv_section(&mut net, dims, m)?;
    Ok(net.b.finish())
}

/// The per-layer cross-attention K/V of `m`, marked as outputs.
fn kv_section(net: &mut Net<'_>, dims: &Dims, m: TensorId) -> Result<(), BuildError> {
    for l in 0..dims.decoder_layers {
        let (k, v) = net.kv_proj(
            &format!("decoder.layers.{l}.cross_attn"),
            m,
            dims.memory_tokens(),
            dims.d,
        )?;
        let (kn, vn) = io::kv(l);
        net.b.output(&kn, k);
        net.b.output(&vn, v);
    }
    Ok(())
}

/// The K/V projections alone (input `M`): the per-observation part of the decoder's work.
pub fn kv_only(dims: &Dims, w: &dyn WeightSource) -> Result<Plan, BuildError> {
    let mut net = Net::new(w);
    let m = net.b.input(io::M, &[dims.memory_tokens(), dims.d]);
    kv_section(&mut net, dims, m)?;
    Ok(net.b.finish())
}

/// The denoise step. Inputs: `noisy_actions [chunk, action]`, `timestep_sinusoid [d]` (see
/// [`crate::transformer::timestep_sinusoid`]) and, when `cached`, `kv.{l}.k`, `kv.{l}.v`
/// `[S, d]` from the observation plan — otherwise `M [S, d]`, projected in every step.
/// Outputs: `model_output [chunk, action]`, `temb [d]`.
pub fn denoise(dims: &Dims, w: &dyn WeightSource, cached: bool) -> Result<Plan, BuildError> {
    let mut net = Net::new(w);
    let Dims {
        d,
        heads,
        ffn,
        chunk,
        action,
        ..
    } = *dims;
    let s = dims.memory_tokens();
    let noisy = net.b.input(io::NOISY, &[chunk, action]);
    let sin = net.b.input(io::SINUSOID, &[d]);
    let kv: Vec<(TensorId, TensorId)> = if cached {
        (0..dims.decoder_layers)
            .map(|l| {
                let (kn, vn) = io::kv(l);
                let (k, v) = (net.b.input(&kn, &[s, d]), net.b.input(&vn, &[s, d]));
                // Set once per observation, read by every step: as outputs they stay alive
                // to the end of the plan, so no later tensor reuses their arena memory.
                net.b.output(&kn, k);
                net.b.output(&vn, v);
                (k, v)
            })
            .collect()
    } else {
        let m = net.b.input(io::M, &[s, d]);
        (0..dims.decoder_layers)
            .map(|l| net.kv_proj(&format!("decoder.layers.{l}.cross_attn"), m, s, d))
            .collect::<Result<_, _>>()?
    };
    let temb = net.mlp("decoder.time_mlp", sin, 1, d, d, d)?;
    net.b.output("temb", temb);
    let a = net.linear(
        "decoder.action_in",
        noisy,
        chunk,
        action,
        d,
        Activation::None,
    )?;
    let pos = net.weight("decoder.action_pos_embed", &[chunk, d])?;
    let a = net.add("decoder:in+pos", a, pos)?;
    let mut x = net.add_row("decoder:x_in", a, temb, d)?;
    for (l, &(k, v)) in kv.iter().enumerate() {
        x = net.decoder_layer(l, x, chunk, k, v, s, d, heads, ffn)?;
    }
    let h = net.layer_norm("decoder.norm", x, chunk, d)?;
    let out = net.linear("decoder.action_out", h, chunk, d, action, Activation::None)?;
    net.b.output(io::MODEL_OUTPUT, out);
    Ok(net.b.finish())
}
