"""Makes a golden pi0 set (the format of shared/golden/pi0_tiny: config.json, pi0_tiny.safetensors,
pi0_tiny_io.safetensors) by running openpi's own JAX pi0 on CPU in float32, at dims of our choice.

The recipe is the shared set's (its README): openpi's initialisation with jax.random.key(0), then
every tensor, in sorted JAX path order, plus numpy default_rng(0) N(0, 0.02) noise cast to float32;
the weights renamed as openpi's convert_jax_model_to_pytorch.py does (general o_proj reshape).
`Ti/14` with the shared set's inputs gives its weights bit for bit and its outputs within 1.1e-5
(XLA's op fusion differs from the original run's).

    scripts/golden-jax.sh OUT_DIR VARIANT [options]      (makes the JAX env, then runs this)

VARIANT is a big_vision SigLIP variant (Ti/14, mu/14, S/16, ...). Options set the Gemma dims
(`--lm`/`--expert` width,depth,mlp,heads,kv_heads,head_dim), image size, action and prompt sizes,
masked cameras and loss times; inputs come from default_rng(1) or `--inputs` (a pi0_tiny_io file).

Needs jax 0.5.3 + flax 0.10.2 and openpi's source at 15a9616 on PYTHONPATH. openpi's model.py and
array_typing.py import torch for their PyTorch paths only; torch (GBs of CUDA wheels) is replaced
by an empty module, which none of the JAX code this runs touches.
"""

import argparse
import json
import os
import sys
import types

torch = types.ModuleType("torch")
torch.Tensor = type("Tensor", (), {})
torch.nn = types.ModuleType("torch.nn")
torch.nn.functional = types.ModuleType("torch.nn.functional")
pytorch_models = types.ModuleType("openpi.models_pytorch")
pytorch_models.pi0_pytorch = types.ModuleType("openpi.models_pytorch.pi0_pytorch")
sys.modules.update({"torch": torch, "torch.nn": torch.nn, "torch.nn.functional": torch.nn.functional,
                    "openpi.models_pytorch": pytorch_models,
                    "openpi.models_pytorch.pi0_pytorch": pytorch_models.pi0_pytorch})

import einops  # noqa: E402
import flax.nnx as nnx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import traverse_util  # noqa: E402
from safetensors.numpy import load_file, save_file  # noqa: E402

import openpi.models.gemma as _gemma  # noqa: E402
import openpi.models.siglip as _siglip  # noqa: E402
from openpi.models import model as _model  # noqa: E402
from openpi.models import pi0 as _pi0  # noqa: E402
from openpi.models import pi0_config  # noqa: E402

CAMERAS = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
VOCAB = 1024
BATCH = 2


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("variant", help="big_vision SigLIP variant, e.g. Ti/14 or mu/14")
    ap.add_argument("--inputs", help="take the inputs from this pi0_tiny_io.safetensors")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--lm", help="PaliGemma LM: width,depth,mlp,heads,kv_heads,head_dim (default gemma 'dummy')")
    ap.add_argument("--expert", help="action expert: width,depth,mlp,heads,kv_heads,head_dim (default 'dummy')")
    ap.add_argument("--action-dim", type=int, default=32)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--max-token-len", type=int, default=48)
    ap.add_argument("--prompt-lens", default="10,20", help="real tokens of the two examples")
    ap.add_argument("--masked", default="1:right_wrist_0_rgb", help="example:camera pairs whose image_mask is false")
    ap.add_argument("--times", default="0.3,0.8", help="flow-matching times of the loss")
    return ap.parse_args()


def gemma_dims(spec):
    w, d, m, h, k, hd = (int(x) for x in spec.split(","))
    return _gemma.Config(width=w, depth=d, mlp_dim=m, num_heads=h, num_kv_heads=k, head_dim=hd)


def build_model(args):
    """openpi's Pi0 at our dims: the variant, vocabulary and image size are module constants
    or literals in openpi, so they are patched before the model is built."""
    _gemma.PALIGEMMA_VOCAB_SIZE = VOCAB
    size = (args.image_size, args.image_size)
    _model.IMAGE_RESOLUTION = size
    _model.preprocess_observation.__kwdefaults__["image_resolution"] = size
    siglip_module, get_config = _siglip.Module, _gemma.get_config
    _siglip.Module = lambda **kw: siglip_module(**{**kw, "variant": args.variant})
    custom = {"lm_custom": args.lm, "expert_custom": args.expert}
    _gemma.get_config = lambda name: gemma_dims(custom[name]) if name in custom else get_config(name)
    cfg = pi0_config.Pi0Config(dtype="float32", paligemma_variant="lm_custom" if args.lm else "dummy",
                               action_expert_variant="expert_custom" if args.expert else "dummy",
                               action_dim=args.action_dim, action_horizon=args.horizon,
                               max_token_len=args.max_token_len)
    model = cfg.create(jax.random.key(0))
    graphdef, state = nnx.split(model)
    flat = traverse_util.flatten_dict(state.to_pure_dict(), sep="/")
    rng = np.random.default_rng(0)
    params = {}
    for name in sorted(flat):
        arr = np.asarray(flat[name], dtype=np.float32)
        params[name] = arr + rng.normal(0.0, 0.02, arr.shape).astype(np.float32)
    state.replace_by_pure_dict(traverse_util.unflatten_dict({k: jnp.asarray(v) for k, v in params.items()}, sep="/"))
    model = nnx.merge(graphdef, state)
    model.eval()
    return cfg, model, params, _gemma.get_config(cfg.paligemma_variant), _gemma.get_config(cfg.action_expert_variant)


def torch_names(p, vision, lm, expert):
    """openpi's convert_jax_model_to_pytorch.py mapping (linear weights [out, in])."""
    pt = {}
    v = "paligemma_with_expert.paligemma.model.vision_tower.vision_model."
    width, heads = vision["width"], vision["num_heads"]
    head_dim = width // heads
    pt[v + "embeddings.patch_embedding.weight"] = p["PaliGemma/img/embedding/kernel"].transpose(3, 2, 0, 1)
    pt[v + "embeddings.patch_embedding.bias"] = p["PaliGemma/img/embedding/bias"]
    pt[v + "embeddings.position_embedding.weight"] = p["PaliGemma/img/pos_embedding"][0]
    blk = "PaliGemma/img/Transformer/encoderblock/"
    att = blk + "MultiHeadDotProductAttention_0/"
    for i in range(vision["depth"]):
        layer = f"{v}encoder.layers.{i}."
        for n, j in [("layer_norm1", "LayerNorm_0"), ("layer_norm2", "LayerNorm_1")]:
            pt[layer + n + ".weight"] = p[blk + j + "/scale"][i]
            pt[layer + n + ".bias"] = p[blk + j + "/bias"][i]
        for j, n in [("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")]:
            pt[layer + f"self_attn.{n}.weight"] = p[att + j + "/kernel"][i].reshape(width, heads * head_dim).T
            pt[layer + f"self_attn.{n}.bias"] = p[att + j + "/bias"][i].reshape(-1)
        pt[layer + "self_attn.out_proj.weight"] = p[att + "out/kernel"][i].reshape(heads * head_dim, width).T
        pt[layer + "self_attn.out_proj.bias"] = p[att + "out/bias"][i]
        for n, j in [("fc1", "Dense_0"), ("fc2", "Dense_1")]:
            pt[layer + f"mlp.{n}.weight"] = p[blk + f"MlpBlock_0/{j}/kernel"][i].T
            pt[layer + f"mlp.{n}.bias"] = p[blk + f"MlpBlock_0/{j}/bias"][i]
    pt[v + "post_layernorm.weight"] = p["PaliGemma/img/Transformer/encoder_norm/scale"]
    pt[v + "post_layernorm.bias"] = p["PaliGemma/img/Transformer/encoder_norm/bias"]
    proj = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear."
    pt[proj + "weight"] = p["PaliGemma/img/head/kernel"].T
    pt[proj + "bias"] = p["PaliGemma/img/head/bias"]
    for sfx, pre, g in [("", "paligemma_with_expert.paligemma.model.language_model.", lm),
                        ("_1", "paligemma_with_expert.gemma_expert.model.", expert)]:
        for i in range(g.depth):
            layer = f"{pre}layers.{i}."
            q = p[f"PaliGemma/llm/layers/attn/q_einsum{sfx}/w"][i]  # [heads, width, head_dim]
            pt[layer + "self_attn.q_proj.weight"] = q.transpose(0, 2, 1).reshape(g.num_heads * g.head_dim, g.width)
            kv = p[f"PaliGemma/llm/layers/attn/kv_einsum{sfx}/w"][i]  # [2, kv_heads, width, head_dim]
            for n, k in [("k_proj", 0), ("v_proj", 1)]:
                pt[layer + f"self_attn.{n}.weight"] = kv[k].transpose(0, 2, 1).reshape(g.num_kv_heads * g.head_dim, g.width)
            o = p[f"PaliGemma/llm/layers/attn/attn_vec_einsum{sfx}/w"][i]  # [heads, head_dim, width]
            pt[layer + "self_attn.o_proj.weight"] = o.transpose(2, 0, 1).reshape(g.width, g.num_heads * g.head_dim)
            gating = p[f"PaliGemma/llm/layers/mlp{sfx}/gating_einsum"][i]
            pt[layer + "mlp.gate_proj.weight"] = gating[0].T
            pt[layer + "mlp.up_proj.weight"] = gating[1].T
            pt[layer + "mlp.down_proj.weight"] = p[f"PaliGemma/llm/layers/mlp{sfx}/linear"][i].T
            pt[layer + "input_layernorm.weight"] = p[f"PaliGemma/llm/layers/pre_attention_norm{sfx}/scale"][i]
            pt[layer + "post_attention_layernorm.weight"] = p[f"PaliGemma/llm/layers/pre_ffw_norm{sfx}/scale"][i]
        pt[pre + "norm.weight"] = p[f"PaliGemma/llm/final_norm{sfx}/scale"]
    pt["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"] = p["PaliGemma/llm/embedder/input_embedding"]
    for n in ["state_proj", "action_in_proj", "action_time_mlp_in", "action_time_mlp_out", "action_out_proj"]:
        pt[n + ".weight"] = p[n + "/kernel"].T
        pt[n + ".bias"] = p[n + "/bias"]
    pt = {k: np.ascontiguousarray(a, dtype=np.float32) for k, a in pt.items()}
    assert sum(a.size for a in pt.values()) == sum(a.size for a in p.values()), "the renaming dropped parameters"
    return pt


def make_inputs(args, cfg):
    if args.inputs:
        src = load_file(args.inputs)
        names = [*(f"image.{c}" for c in CAMERAS), *(f"image_mask.{c}" for c in CAMERAS), "tokenized_prompt",
                 "tokenized_prompt_mask", "state", "noise", "actions", "time"]
        return {k: src[k] for k in names}
    r = np.random.default_rng(1)
    size = args.image_size
    inp = {}
    yy, xx = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    for c in CAMERAS:
        # Smooth patterns in [-1, 1]: upsampled 8x8 noise plus a sinusoid.
        low = r.normal(0, 1, (BATCH, 8, 8, 3))
        up = np.repeat(np.repeat(low, -(-size // 8), axis=1), -(-size // 8), axis=2)[:, :size, :size]
        wave = (np.sin(xx / 9.0 + r.uniform(0, 6)) * np.cos(yy / 13.0))[None, :, :, None]
        inp[f"image.{c}"] = np.tanh(up + 0.5 * wave).astype(np.float32)
    masked = {tuple(pair.split(":")) for pair in args.masked.split(",") if pair}
    for c in CAMERAS:
        inp[f"image_mask.{c}"] = np.array([(str(b), c) not in masked for b in range(BATCH)])
    tokens = np.zeros((BATCH, cfg.max_token_len), np.int32)
    mask = np.zeros((BATCH, cfg.max_token_len), bool)
    for b, n in enumerate(int(x) for x in args.prompt_lens.split(",")):
        tokens[b, 0] = 2  # Gemma BOS
        tokens[b, 1:n] = r.integers(3, VOCAB, n - 1)
        mask[b, :n] = True
    inp["tokenized_prompt"], inp["tokenized_prompt_mask"] = tokens, mask
    inp["state"] = r.normal(0, 1, (BATCH, cfg.action_dim)).astype(np.float32)
    inp["noise"] = r.normal(0, 1, (BATCH, cfg.action_horizon, cfg.action_dim)).astype(np.float32)
    inp["actions"] = r.normal(0, 1, (BATCH, cfg.action_horizon, cfg.action_dim)).astype(np.float32)
    inp["time"] = np.array([float(x) for x in args.times.split(",")], np.float32)
    return inp


def reference_outputs(cfg, model, inp):
    """The shared set's outputs, each computed by openpi's own methods."""
    obs = _model.Observation(
        images={c: jnp.asarray(inp[f"image.{c}"]) for c in CAMERAS},
        image_masks={c: jnp.asarray(inp[f"image_mask.{c}"]) for c in CAMERAS},
        state=jnp.asarray(inp["state"]),
        tokenized_prompt=jnp.asarray(inp["tokenized_prompt"]),
        tokenized_prompt_mask=jnp.asarray(inp["tokenized_prompt_mask"]),
    )
    noise, actions, time = (jnp.asarray(inp[k]) for k in ["noise", "actions", "time"])
    horizon = cfg.action_horizon
    out = {f"img_tokens.{c}": model.PaliGemma.img(obs.images[c], train=False)[0] for c in CAMERAS}
    prefix, prefix_mask, prefix_ar = model.embed_prefix(obs)
    out.update(prefix_embs=prefix, prefix_pad_mask=prefix_mask, prefix_ar_mask=prefix_ar)
    (prefix_out, _), kv_cache = model.PaliGemma.llm(
        [prefix, None], mask=_pi0.make_attn_mask(prefix_mask, prefix_ar), positions=jnp.cumsum(prefix_mask, axis=1) - 1)
    out["prefix_out"] = prefix_out
    out["kv_cache_k"], out["kv_cache_v"] = kv_cache

    def velocity(x_t, t):
        # The body of sample_actions' step (KV-cache path).
        suffix, suffix_mask, suffix_ar, _ = model.embed_suffix(obs, x_t, jnp.broadcast_to(t, BATCH))
        full = jnp.concatenate([einops.repeat(prefix_mask, "b p -> b s p", s=suffix.shape[1]),
                                _pi0.make_attn_mask(suffix_mask, suffix_ar)], axis=-1)
        positions = jnp.sum(prefix_mask, axis=-1)[:, None] + jnp.cumsum(suffix_mask, axis=-1) - 1
        (_, suffix_out), _ = model.PaliGemma.llm([None, suffix], mask=full, positions=positions, kv_cache=kv_cache,
                                                 adarms_cond=[None, None])
        return model.action_out_proj(suffix_out[:, -horizon:])

    suffix, suffix_mask, suffix_ar, _ = model.embed_suffix(obs, noise, jnp.ones(BATCH))
    out.update(suffix_embs_t1=suffix, suffix_pad_mask=suffix_mask, suffix_ar_mask=suffix_ar)
    out["v_t_at_t1"] = velocity(noise, jnp.float32(1.0))
    out["sampled_actions"] = model.sample_actions(jax.random.key(0), obs, num_steps=10, noise=noise)
    times, vs, xs = [], [], [noise]
    t, x = jnp.float32(1.0), noise
    for _ in range(10):
        times.append(t)
        vs.append(velocity(x, t))
        x = x + jnp.float32(-0.1) * vs[-1]
        xs.append(x)
        t = t + jnp.float32(-0.1)
    out.update(euler_times=jnp.stack(times), euler_v_steps=jnp.stack(vs), euler_x_steps=jnp.stack(xs))
    # compute_loss with the given noise and time (prefix + suffix in one pass).
    te = time[:, None, None]
    x_t, u_t = te * noise + (1 - te) * actions, noise - actions
    suffix, suffix_mask, suffix_ar, _ = model.embed_suffix(obs, x_t, time)
    in_mask = jnp.concatenate([prefix_mask, suffix_mask], axis=1)
    ar = jnp.concatenate([prefix_ar, suffix_ar], axis=0)
    (_, suffix_out), _ = model.PaliGemma.llm([prefix, suffix], mask=_pi0.make_attn_mask(in_mask, ar),
                                             positions=jnp.cumsum(in_mask, axis=1) - 1, adarms_cond=[None, None])
    v_t = model.action_out_proj(suffix_out[:, -horizon:])
    out.update(loss_x_t=x_t, loss_u_t=u_t, loss_v_t=v_t, loss_elementwise=jnp.square(v_t - u_t))
    out["loss"] = jnp.mean(out["loss_elementwise"], axis=-1)
    return {k: np.asarray(a) for k, a in out.items()}


def gemma_section(g, variant, lm):
    sec = {"variant": variant, "width": g.width, "depth": g.depth, "mlp_dim": g.mlp_dim, "num_heads": g.num_heads,
           "num_kv_heads": g.num_kv_heads, "head_dim": g.head_dim, "rms_norm_eps": 1e-6, "mlp_act": "gelu_tanh"}
    if lm:
        sec.update(vocab_size=VOCAB, rope_max_wavelength=10000)
    return sec


def main():
    args = parse_args()
    cfg, model, params, lm, expert = build_model(args)
    vision = _siglip.decode_variant(args.variant)
    patch = vision["patch_size"][0]
    patches = (args.image_size // patch) ** 2
    weights = torch_names(params, vision, lm, expert)
    inp = make_inputs(args, cfg)
    out = reference_outputs(cfg, model, inp)
    config = {
        "openpi_commit": "15a9616a00943ada6c20a0f158e3adb39df2ccac",
        "model": "pi0 (pi05=False, not FAST)",
        "compute_dtype": "float32 (Pi0Config.dtype='float32')",
        "made_by": "envs/python/tools/golden_jax.py " + " ".join(sys.argv[1:]),
        "vision": {"variant": args.variant, "width": vision["width"], "depth": vision["depth"],
                   "num_heads": vision["num_heads"], "head_dim": vision["width"] // vision["num_heads"],
                   "mlp_dim": vision["mlp_dim"], "patch_size": patch, "image_size": args.image_size,
                   "num_patches": patches, "posemb": "learned", "pool_type": "none", "layer_norm_eps": 1e-6,
                   "mlp_act": "gelu_tanh"},
        "paligemma_lm": gemma_section(lm, cfg.paligemma_variant, True),
        "action_expert": gemma_section(expert, cfg.action_expert_variant, False),
        "action_dim": cfg.action_dim, "action_horizon": cfg.action_horizon, "max_token_len": cfg.max_token_len,
        "num_denoising_steps": 10,
        "time_posemb": {"min_period": 0.004, "max_period": 4.0, "dim": expert.width, "layout": "[sin, cos]"},
        "prefix_len": 3 * patches + cfg.max_token_len, "suffix_len": 1 + cfg.action_horizon,
        "image_keys": CAMERAS, "batch_size": BATCH,
        "seeds": {"jax_init_key": 0, "numpy_perturb_default_rng": 0, "perturb_std": 0.02,
                  "numpy_inputs_default_rng": None if args.inputs else 1},
        "inputs": os.path.basename(args.inputs) if args.inputs else
        f"default_rng(1): prompt lengths {args.prompt_lens}, image_mask false at {args.masked}, times {args.times}",
        "num_params": int(sum(a.size for a in weights.values())),
    }
    os.makedirs(args.out_dir, exist_ok=True)
    save_file(weights, os.path.join(args.out_dir, "pi0_tiny.safetensors"))
    save_file({**inp, **out}, os.path.join(args.out_dir, "pi0_tiny_io.safetensors"))
    with open(os.path.join(args.out_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
        f.write("\n")
    print(f"{args.out_dir}: {config['num_params']} parameters; max |v_t_at_t1| {np.abs(out['v_t_at_t1']).max():.3f},"
          f" max loss_elementwise {out['loss_elementwise'].max():.2f}")


if __name__ == "__main__":
    main()
