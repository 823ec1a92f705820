//! The SigLIP vision tower (HF `SiglipVisionModel`, no pooling head) and
//! PaliGemma's projector to the Gemma width; also SmolVLM's tower (the same
//! encoder, with NaViT-style bucketed position ids) and its connector (pixel
//! shuffle, then a projection without bias).
//!
//! Our own implementation rather than candle-transformers' `siglip`: the
//! patch embedding must take the hindsight image as extra channels whose
//! weights can be skipped when they are zero (a pi0 checkpoint then gives
//! bit-identical actions), and it runs as one matmul over all patches.

use super::config::{ModelDims, VisionDims};
use super::layers::{apply, attention_heads, gelu, layer_norm, Dense, Kernels, Rows};
use super::weights::{Weights, WeightsError, PROJECTOR, VISION};
use crate::imaging::PlanarImage;
use candle_core::{Device, Result, Tensor};

const LN_EPS: f32 = 1e-6;

struct EncoderLayer {
    ln1: (Tensor, Tensor),
    q: Dense,
    k: Dense,
    v: Dense,
    out: Dense,
    ln2: (Tensor, Tensor),
    fc1: Dense,
    fc2: Dense,
}

/// What maps the tower's output to the language model's width.
enum Head {
    /// PaliGemma: one linear layer per token.
    Projector(Dense),
    /// SmolVLM: `scale × scale` neighbouring tokens folded into one, then
    /// a linear layer.
    Connector { scale: usize, proj: Dense },
}

/// The vision encoder and its head to the language model's width: PaliGemma's
/// SigLIP with its projector, or SmolVLM's tower with its pixel-shuffle connector.
pub struct VisionTower {
    /// The RGB part of the patch embedding, `[hidden, 3·p·p]` as a matrix,
    /// with its bias.
    patch_rgb: Dense,
    /// The whole 6-channel patch embedding, `[hidden, 6·p·p]` (RGB, then the
    /// hindsight channels): one product over both instead of one each and
    /// a sum. `None` when the hindsight weights are absent or all zero.
    patch_fused: Option<Dense>,
    position: Tensor,
    layers: Vec<EncoderLayer>,
    post_ln: (Tensor, Tensor),
    head: Head,
    heads: usize,
    patch: usize,
    image_size: usize,
    eps: f32,
    kernels: Kernels,
}

fn lin(w: &Weights, name: &str, kernels: Kernels) -> std::result::Result<Dense, WeightsError> {
    Dense::load(w, name, true, kernels, Rows::Many)
}

fn norm(w: &Weights, name: &str) -> std::result::Result<(Tensor, Tensor), WeightsError> {
    Ok((
        w.get(&format!("{name}.weight"))?,
        w.get(&format!("{name}.bias"))?,
    ))
}

fn candle_err(name: &str) -> impl Fn(candle_core::Error) -> WeightsError + '_ {
    move |source| WeightsError::Candle {
        name: name.to_string(),
        source,
    }
}

/// SmolVLM's position ids for a full `side × side` patch grid over a
/// position table of `grid × grid`, computed as transformers'
/// `SmolVLMVisionEmbeddings` does (f32 fractional coordinates bucketised
/// against `arange(1/grid, 1, 1/grid)`): the identity when `side == grid`.
pub fn bucketed_positions(side: usize, grid: usize) -> Vec<u32> {
    let step_b = 1.0 / grid as f64;
    let n = ((1.0 - step_b) / step_b).ceil().max(0.0) as usize;
    let bounds: Vec<f32> = (0..n)
        .map(|i| (step_b + i as f64 * step_b) as f32)
        .collect();
    let step = (1.0f64 / side as f64) as f32;
    let bucket = |i: usize| -> u32 {
        let x = (i as f32 * step).min((1.0f64 - 1e-6) as f32);
        bounds.iter().filter(|&&b| b <= x).count() as u32
    };
    let mut out = Vec::with_capacity(side * side);
    for h in 0..side {
        for w in 0..side {
            out.push(bucket(h) * grid as u32 + bucket(w));
        }
    }
    out
}

impl VisionTower {
    /// PaliGemma's SigLIP tower and projector, sized by `dims`; fails when a
    /// tensor is missing.
    pub fn new(
        w: &Weights,
        dims: &ModelDims,
        kernels: Kernels,
    ) -> std::result::Result<Self, WeightsError> {
        let head = Head::Projector(lin(w, PROJECTOR, kernels)?);
        Self::build(
            w,
            VISION,
            &dims.vision,
            dims.image_size,
            LN_EPS,
            head,
            None,
            kernels,
        )
    }

    /// SmolVLM's tower under `prefix`, its connector at `connector`, for
    /// `image_size` inputs; the position table covers `grid_size` pixels.
    #[allow(clippy::too_many_arguments)]
    pub fn smolvlm(
        w: &Weights,
        prefix: &str,
        connector: &str,
        vision: &VisionDims,
        image_size: usize,
        grid_size: usize,
        scale: usize,
        eps: f32,
        kernels: Kernels,
    ) -> std::result::Result<Self, WeightsError> {
        let proj = Dense::load(w, connector, false, kernels, Rows::Many)?;
        let p = vision.patch_size;
        let ids = bucketed_positions(image_size / p, grid_size / p);
        Self::build(
            w,
            prefix,
            vision,
            image_size,
            eps,
            Head::Connector { scale, proj },
            Some(ids),
            kernels,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn build(
        w: &Weights,
        prefix: &str,
        v: &VisionDims,
        image_size: usize,
        eps: f32,
        head: Head,
        position_ids: Option<Vec<u32>>,
        kernels: Kernels,
    ) -> std::result::Result<Self, WeightsError> {
        let name = format!("{prefix}.embeddings.patch_embedding.weight");
        let conv = w.get(&name)?; // [hidden, C, p, p]
        let channels = conv.dim(1).map_err(candle_err(&name))?;
        let p = v.patch_size;
        let rgb = conv
            .narrow(1, 0, 3)
            .and_then(|t| t.contiguous())
            .and_then(|t| t.reshape((v.hidden_size, 3 * p * p)))
            .map_err(candle_err(&name))?;
        let bias = w.get(&format!("{prefix}.embeddings.patch_embedding.bias"))?;
        let fused = if channels == 6 {
            let h = conv.narrow(1, 3, 3).map_err(candle_err(&name))?;
            // All-zero hindsight weights (a pi0 checkpoint loaded for
            // channel fusion) contribute exactly nothing: skip them. Kept
            // while training, where they are parameters that will move.
            let zero = kernels == Kernels::Fast
                && h.abs()
                    .and_then(|a| a.max_all())
                    .and_then(|m| m.to_scalar::<f32>())
                    .map_err(candle_err(&name))?
                    == 0.0;
            if zero {
                None
            } else {
                let whole = conv
                    .reshape((v.hidden_size, 6 * p * p))
                    .map_err(candle_err(&name))?;
                Some(
                    Dense::new(&whole, Some(bias.clone()), kernels, Rows::Many)
                        .map_err(candle_err(&name))?,
                )
            }
        } else {
            None
        };
        let rgb = Dense::new(&rgb, Some(bias), kernels, Rows::Many).map_err(candle_err(&name))?;
        let mut layers = Vec::with_capacity(v.num_hidden_layers);
        for i in 0..v.num_hidden_layers {
            let l = format!("{prefix}.encoder.layers.{i}");
            layers.push(EncoderLayer {
                ln1: norm(w, &format!("{l}.layer_norm1"))?,
                q: lin(w, &format!("{l}.self_attn.q_proj"), kernels)?,
                k: lin(w, &format!("{l}.self_attn.k_proj"), kernels)?,
                v: lin(w, &format!("{l}.self_attn.v_proj"), kernels)?,
                out: lin(w, &format!("{l}.self_attn.out_proj"), kernels)?,
                ln2: norm(w, &format!("{l}.layer_norm2"))?,
                fc1: lin(w, &format!("{l}.mlp.fc1"), kernels)?,
                fc2: lin(w, &format!("{l}.mlp.fc2"), kernels)?,
            });
        }
        let pos_name = format!("{prefix}.embeddings.position_embedding.weight");
        let mut position = w.get(&pos_name)?;
        if let Some(ids) = position_ids {
            let n = ids.len();
            position = Tensor::from_vec(ids, n, position.device())
                .and_then(|ids| position.index_select(&ids, 0))
                .map_err(candle_err(&pos_name))?;
        }
        Ok(Self {
            patch_rgb: rgb,
            patch_fused: fused,
            position,
            layers,
            post_ln: norm(w, &format!("{prefix}.post_layernorm"))?,
            head,
            heads: v.num_attention_heads,
            patch: p,
            image_size,
            eps,
            kernels,
        })
    }

    /// Whether the hindsight channels carry weights (else CTE input is moot).
    pub fn uses_hindsight(&self) -> bool {
        self.patch_fused.is_some()
    }

    /// The patch matrix of `images` (and their hindsight images) for this
    /// tower: see [`patch_matrix`].
    pub fn patch_matrix(
        &self,
        images: &[&PlanarImage],
        hindsight: Option<&[&PlanarImage]>,
        device: &Device,
    ) -> Result<Tensor> {
        patch_matrix(images, hindsight, self.image_size, self.patch, device)
    }

    /// The patch embedding (SigLIP's conv, stride p) of a patch matrix
    /// `[N, P, C·p·p]`, by its row length: RGB, or RGB and hindsight.
    fn patch_embedding(&self, patches: &Tensor) -> Result<Tensor> {
        let (len, p) = (patches.dim(2)?, self.patch);
        match &self.patch_fused {
            _ if len == 3 * p * p => self.patch_rgb.forward(patches),
            Some(fused) if len == 6 * p * p => fused.forward(patches),
            fused => candle_core::bail!(
                "a patch row of {len} values, the tower takes 3·{p}² (RGB){}",
                if fused.is_some() {
                    format!(" or 6·{p}² (RGB and hindsight)")
                } else {
                    String::new()
                }
            ),
        }
    }

    /// Image tokens `[N, P, vlm_width]` from the patch matrix `[N, P, C·p·p]`
    /// (values in [−1, 1], each row (channel, row, column) like the conv
    /// weight): C = 3 for RGB, 6 for RGB and the hindsight channels.
    pub fn forward_patches(&self, patches: &Tensor) -> Result<Tensor> {
        let (_, n, _) = patches.dims3()?;
        let grid = self.image_size / self.patch;
        if n != grid * grid {
            candle_core::bail!(
                "{n} patches per image, the tower takes {} ({}px images)",
                grid * grid,
                self.image_size
            );
        }
        let mut x = self
            .patch_embedding(patches)?
            .broadcast_add(&self.position)?;
        let k = self.kernels;
        let hidden = x.dim(2)?;
        let head_dim = hidden / self.heads;
        let scale = (head_dim as f64).powf(-0.5);
        let eps = self.eps;
        for layer in &self.layers {
            let h = layer_norm(&x, &layer.ln1.0, &layer.ln1.1, eps, k)?;
            let q = apply(&layer.q, &h)?;
            let kk = apply(&layer.k, &h)?;
            let v = apply(&layer.v, &h)?;
            let att = attention_heads(&q, &kk, &v, self.heads, scale, k)?;
            x = (x + apply(&layer.out, &att)?)?;
            let h = layer_norm(&x, &layer.ln2.0, &layer.ln2.1, eps, k)?;
            let h = apply(&layer.fc2, &gelu(&apply(&layer.fc1, &h)?, k)?)?;
            x = (x + h)?;
        }
        let x = layer_norm(&x, &self.post_ln.0, &self.post_ln.1, eps, k)?;
        match &self.head {
            Head::Projector(p) => apply(p, &x),
            Head::Connector { scale, proj } => apply(proj, &pixel_shuffle(&x, *scale)?),
        }
    }
}

/// The patch matrix `[N, P, C·p·p]` of a stride-`p` patch embedding, in
/// [−1, 1], straight from planar [0, 1] images of side `s`: their RGB
/// planes, then (C = 6) their hindsight images' planes, each row (channel,
/// row, column) like the conv weight. In one pass, the values and places
/// that mapping, stacking and permuting them as tensors would give.
pub fn patch_matrix(
    images: &[&PlanarImage],
    hindsight: Option<&[&PlanarImage]>,
    s: usize,
    p: usize,
    device: &Device,
) -> Result<Tensor> {
    if let Some(h) = hindsight {
        if h.len() != images.len() {
            candle_core::bail!("{} hindsight images for {} images", h.len(), images.len());
        }
    }
    let channels = if hindsight.is_some() { 6 } else { 3 };
    let (patches, row) = ((s / p) * (s / p), channels * p * p);
    let mut data = vec![0f32; images.len() * patches * row];
    for (i, image) in images.iter().enumerate() {
        let out = &mut data[i * patches * row..(i + 1) * patches * row];
        let inputs = std::iter::once(*image).chain(hindsight.map(|h| h[i]));
        for (k, img) in inputs.enumerate() {
            if img.channels != 3 || img.height != s || img.width != s {
                candle_core::bail!(
                    "image slot is {}x{}x{}, the model expects 3x{s}x{s}",
                    img.channels,
                    img.height,
                    img.width
                );
            }
            for c in 0..3 {
                let at = (3 * k + c) * p * p;
                fibvla_kernels::patch_rows(img.plane(c), s, p, row, &mut out[at..]);
            }
        }
    }
    Tensor::from_vec(data, (images.len(), patches, row), device)
}

/// [`patch_matrix`] by candle's tensor arithmetic: the images mapped to
/// [−1, 1], the hindsight planes stacked after them, then permuted. The
/// route the one pass replaced, kept as its reference for the tests and
/// `fibvla bench kernels`.
pub fn patch_matrix_by_tensors(
    images: &[&PlanarImage],
    hindsight: Option<&[&PlanarImage]>,
    s: usize,
    p: usize,
    device: &Device,
) -> Result<Tensor> {
    let pixels = |imgs: &[&PlanarImage]| {
        let data: Vec<f32> = imgs
            .iter()
            .flat_map(|i| i.data.iter().map(|&v| v * 2.0 - 1.0))
            .collect();
        Tensor::from_vec(data, (imgs.len(), 3, s, s), device)
    };
    let mut x = pixels(images)?;
    if let Some(h) = hindsight {
        x = Tensor::cat(&[&x, &pixels(h)?], 1)?;
    }
    patches(&x, p)
}

/// `[N, C, S, S]` → `[N, P, C·p·p]` for patches of side `p`, each patch
/// vector ordered (channel, row, column) like the conv weight.
fn patches(images: &Tensor, p: usize) -> Result<Tensor> {
    let (n, c, s, _) = images.dims4()?;
    let side = s / p;
    images
        .reshape((n, c, side, p, side, p))?
        .permute((0, 2, 4, 1, 3, 5))?
        .contiguous()?
        .reshape((n, side * side, c * p * p))
}

/// `[N, side², d]` → `[N, (side/s)², d·s²]`: each output token holds an
/// `s × s` block of patches, ordered (block row, block column), its vector
/// (row in block, column in block, channel) as transformers' SmolVLM
/// connector lays it out.
fn pixel_shuffle(x: &Tensor, s: usize) -> Result<Tensor> {
    let (n, seq, d) = x.dims3()?;
    let side = (seq as f64).sqrt() as usize;
    if side * side != seq || !side.is_multiple_of(s) {
        candle_core::bail!("pixel shuffle of {seq} tokens by {s}");
    }
    let b = side / s;
    x.reshape((n, b, s, b, s, d))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?
        .reshape((n, b * b, s * s * d))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::make::{options_manifest, random_weights, MakeOptions, Preset};
    use crate::model::weights::PATCH_EMBEDDING;
    use crate::model::HistoryConfig;
    use candle_core::Device;

    /// A tiny channel-fusion tower with random weights, its weights and
    /// the options that sized it.
    fn fusion_tower() -> (VisionTower, Weights, MakeOptions) {
        let mut opts = MakeOptions::new(Preset::Tiny, 3);
        opts.history = HistoryConfig::preset("fibvla").unwrap();
        let manifest = options_manifest(&opts).unwrap();
        let w = Weights::from_map(random_weights(&manifest, &opts.dims, 3, &Device::Cpu).unwrap());
        let tower = VisionTower::new(&w, &opts.dims, Kernels::Fast).unwrap();
        (tower, w, opts)
    }

    /// With channel fusion, an image and its hindsight image embed as
    /// PyTorch's 6-channel conv over both (RGB first) would: the one
    /// product over the whole weight is that conv, not a reordering of it.
    #[test]
    fn hindsight_channels_embed_as_the_six_channel_conv() {
        let dev = Device::Cpu;
        let (tower, w, opts) = fusion_tower();
        assert!(tower.uses_hindsight());
        let (s, p) = (opts.dims.image_size, opts.dims.vision.patch_size);
        let images = Tensor::randn(0f32, 1.0, (2, 3, s, s), &dev).unwrap();
        let hindsight = Tensor::rand(0f32, 1.0, (2, 3, s, s), &dev).unwrap();
        let both = Tensor::cat(&[&images, &hindsight], 1).unwrap();
        let got = tower.patch_embedding(&patches(&both, p).unwrap()).unwrap();

        let conv = w.get(PATCH_EMBEDDING).unwrap();
        let bias = w
            .get(&format!("{VISION}.embeddings.patch_embedding.bias"))
            .unwrap();
        let want = Tensor::cat(&[&images, &hindsight], 1)
            .unwrap()
            .conv2d(&conv, 0, p, 1, 1)
            .unwrap()
            .flatten_from(2)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .broadcast_add(&bias)
            .unwrap();
        let err = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(err < 1e-5, "max |Δ| = {err}");
    }

    /// The patch matrix built from planar images in one pass holds, bit
    /// for bit, what mapping them to [−1, 1], stacking them with their
    /// hindsight images and permuting as tensors gives.
    #[test]
    fn patch_matrix_is_the_tensor_route_bit_for_bit() {
        let dev = Device::Cpu;
        let (tower, _, opts) = fusion_tower();
        let s = opts.dims.image_size;
        let planar = |seed: u64| {
            let mut x = seed;
            let data = (0..3 * s * s)
                .map(|_| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (x >> 40) as f32 / (1u64 << 24) as f32
                })
                .collect();
            PlanarImage {
                channels: 3,
                height: s,
                width: s,
                data,
            }
        };
        let images = [planar(1), planar(2)];
        let hindsight = [planar(3), planar(4)];
        fn refs(imgs: &[PlanarImage]) -> Vec<&PlanarImage> {
            imgs.iter().collect()
        }
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.into_iter().map(f32::to_bits).collect()
        };
        let p = opts.dims.vision.patch_size;
        let rgb = tower.patch_matrix(&refs(&images), None, &dev).unwrap();
        let want = patch_matrix_by_tensors(&refs(&images), None, s, p, &dev).unwrap();
        assert_eq!(rgb.dims(), want.dims());
        assert_eq!(bits(&rgb), bits(&want));
        let hs = refs(&hindsight);
        let six = tower.patch_matrix(&refs(&images), Some(&hs), &dev).unwrap();
        let want = patch_matrix_by_tensors(&refs(&images), Some(&hs), s, p, &dev).unwrap();
        assert_eq!(six.dims(), want.dims());
        assert_eq!(bits(&six), bits(&want));
        // A hindsight image per image, and images of the tower's size.
        let e = tower
            .patch_matrix(&refs(&images), Some(&hs[..1]), &dev)
            .unwrap_err();
        assert!(
            e.to_string().contains("1 hindsight images for 2 images"),
            "{e}"
        );
        let small = PlanarImage::zeros(3, s / 2, s / 2);
        let e = tower.patch_matrix(&[&small], None, &dev).unwrap_err();
        assert!(e.to_string().contains("the model expects"), "{e}");
    }
}
