"""`import-corl`: CORL's DT (`algorithms/offline/dt.py`) checkpoint, `dt_checkpoint.pt` =
`{"model_state", "state_mean", "state_std"}`, with the run's `config.yaml` beside it, to a cedm
policy file.

CORL's model (examples/imported/corl_dt.py has it): tokens `(R, s, a)` per step, each
`Linear(x) + timestep_emb[t]`, `emb_norm`, pre-LN blocks (`norm1`, `nn.MultiheadAttention` with
`in_proj_weight [3H, H]` and `out_proj`, `norm2`, MLP `Linear(H, 4H)`, exact GELU, `Linear(4H,
H)`), `out_norm`, then `tanh(action_head) * max_action` of the state tokens. That is the DT
layout's forward exactly: the renames and transposes below (`TABLE`, the one place they happen)
make it the policy file's DT, with exact GELU and `max_action` recorded in its config. CORL's
evaluation feeds a growing window with no padding, which is what cedm's DT computes.

Its wrapper normalises the state with the checkpoint's `state_mean`/`state_std` (the dataset's
std + 1e-6 already) and scales rewards by `reward_scale` (the return-to-go is `target *
reward_scale - sum r * reward_scale`, so the policy's return scale is `1 / reward_scale`).
"""

from pathlib import Path

import numpy as np
import torch

from .policy import check_env_dims, fail, load_env_dataset, write_policy

# CORL's TrainConfig defaults, for a checkpoint without its config.yaml
DEFAULTS = dict(max_action=1.0, reward_scale=0.001)

# CORL name -> (DT layout name, transposed): nn.Linear weights are [out, in] and the DT layout's
# GPT-2 Conv1D weights [in, out]; LayerNorms, biases and the embeddings keep their shape
TABLE = {
    "timestep_emb.weight": ("embed_timestep.weight", False),
    "return_emb.weight": ("embed_return.weight", False),
    "return_emb.bias": ("embed_return.bias", False),
    "state_emb.weight": ("embed_state.weight", False),
    "state_emb.bias": ("embed_state.bias", False),
    "action_emb.weight": ("embed_action.weight", False),
    "action_emb.bias": ("embed_action.bias", False),
    "emb_norm.weight": ("embed_ln.weight", False),
    "emb_norm.bias": ("embed_ln.bias", False),
    "out_norm.weight": ("transformer.ln_f.weight", False),
    "out_norm.bias": ("transformer.ln_f.bias", False),
    "action_head.0.weight": ("predict_action.0.weight", False),
    "action_head.0.bias": ("predict_action.0.bias", False),
}
BLOCK = {
    "norm1.weight": ("ln_1.weight", False),
    "norm1.bias": ("ln_1.bias", False),
    "attention.in_proj_weight": ("attn.c_attn.weight", True),  # [3H, H] (q; k; v) -> [H, 3H] (q | k | v)
    "attention.in_proj_bias": ("attn.c_attn.bias", False),
    "attention.out_proj.weight": ("attn.c_proj.weight", True),
    "attention.out_proj.bias": ("attn.c_proj.bias", False),
    "norm2.weight": ("ln_2.weight", False),
    "norm2.bias": ("ln_2.bias", False),
    "mlp.0.weight": ("mlp.c_fc.weight", True),
    "mlp.0.bias": ("mlp.c_fc.bias", False),
    "mlp.2.weight": ("mlp.c_proj.weight", True),
    "mlp.2.bias": ("mlp.c_proj.bias", False),
}


def load(path):
    """The checkpoint's dict, read without running its pickle's code (numpy arrays allowed)."""
    if not Path(path).is_file():
        fail(f"{path} is not a file; give CORL's dt_checkpoint.pt")
    np_globals = [np._core.multiarray._reconstruct, np.ndarray, np.dtype]
    np_globals += [type(np.dtype(t)) for t in (np.float32, np.float64)]
    try:
        with torch.serialization.safe_globals(np_globals):
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"cannot load {path}: {e}. Expected CORL's dt_checkpoint.pt, written by torch.save")
    if not isinstance(obj, dict) or "model_state" not in obj:
        fail(
            f"{path} is not CORL's DT checkpoint: it has no 'model_state' (CORL saves "
            "{'model_state', 'state_mean', 'state_std'})"
        )
    for k in ("state_mean", "state_std"):
        if k not in obj:
            fail(f"{path} has no '{k}': CORL's dt_checkpoint.pt carries the normalisation its wrapper used")
    return obj


def read_config(path):
    import yaml

    try:
        cfg = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        fail(f"cannot read CORL's config {path}: {e}")
    if not isinstance(cfg, dict):
        fail(f"{path} is not a CORL TrainConfig (a YAML mapping)")
    return cfg


def vector(v, what, n, path):
    a = np.asarray(v.numpy() if isinstance(v, torch.Tensor) else v, np.float64).reshape(-1)
    if a.size != n:
        fail(f"{path}: {what} holds {a.size} numbers but the model's state_dim is {n}")
    if not np.isfinite(a).all():
        fail(f"{path}: {what} holds NaN or Inf")
    return a.astype(np.float32)


def sizes(sd, cfg, num_heads, path, cfg_path):
    def shape(name):
        if name not in sd:
            fail(f"{path}: model_state has no '{name}': not CORL's DecisionTransformer")
        return tuple(sd[name].shape)

    h, s = shape("state_emb.weight")
    a = shape("action_emb.weight")[1]
    rows = shape("timestep_emb.weight")[0]
    n_layer = 0
    while f"blocks.{n_layer}.norm1.weight" in sd:
        n_layer += 1
    if n_layer == 0:
        fail(f"{path}: model_state has no blocks.0.norm1.weight: not CORL's DecisionTransformer")
    t3 = shape("blocks.0.causal_mask")[0]
    if t3 % 3:
        fail(f"{path}: blocks.0.causal_mask is {t3} square, not 3 * seq_len")
    found = dict(embedding_dim=h, num_layers=n_layer, seq_len=t3 // 3, episode_len=rows - t3 // 3)
    for key, v in found.items():
        if key in cfg and int(cfg[key]) != v:
            fail(f"{cfg_path}: {key} = {cfg[key]} but the checkpoint's shapes give {v}; is it this run's config?")
    heads = cfg.get("num_heads")
    if heads is not None and num_heads is not None and int(heads) != num_heads:
        fail(f"--num-heads {num_heads} contradicts {cfg_path}'s num_heads {heads}; drop the flag")
    heads = num_heads if heads is None else int(heads)
    if heads is None:
        fail(f"{path}: the heads cannot be read from the shapes and there is no config.yaml; give --num-heads")
    if h % heads:
        fail(f"num_heads {heads} does not divide embedding_dim {h}")
    return dict(
        hidden_size=h,
        state_dim=s,
        act_dim=a,
        n_layer=n_layer,
        n_head=heads,
        n_inner=4 * h,
        max_ep_len=rows,
        context_len=t3 // 3,
    )


def to_dt_layout(sd, z, path):
    """CORL names -> the policy file's DT names through `TABLE`/`BLOCK`, every tensor accounted for."""
    table = dict(TABLE)
    for i in range(z["n_layer"]):
        table.update({f"blocks.{i}.{k}": (f"transformer.h.{i}.{v}", t) for k, (v, t) in BLOCK.items()})
    skip = {f"blocks.{i}.causal_mask" for i in range(z["n_layer"])}
    extra = sorted(set(sd) - set(table) - skip)
    if extra:
        fail(f"{path}: model_state has tensors CORL's DecisionTransformer does not: {', '.join(extra[:5])}")
    out = {}
    for k, (name, transpose) in table.items():
        if k not in sd:
            fail(f"{path}: model_state has no '{k}': not a whole CORL DecisionTransformer")
        v = sd[k].float()
        out[name] = v.t().contiguous() if transpose else v
    h, s, a, inner = z["hidden_size"], z["state_dim"], z["act_dim"], z["n_inner"]
    want = {
        "embed_return.weight": (h, 1),
        "embed_action.weight": (h, a),
        "predict_action.0.weight": (a, h),
        "embed_state.weight": (h, s),
    }
    for i in range(z["n_layer"]):
        b = f"transformer.h.{i}."
        want.update(
            {
                b + "attn.c_attn.weight": (h, 3 * h),
                b + "attn.c_proj.weight": (h, h),
                b + "mlp.c_fc.weight": (h, inner),
                b + "mlp.c_proj.weight": (inner, h),
            }
        )
    for name, shp in want.items():
        if tuple(out[name].shape) != shp:
            fail(f"{path}: '{name}' comes out {list(out[name].shape)}, expected {list(shp)} for embedding_dim {h}")
    return out


def import_corl(
    checkpoint, env, out, *, config=None, num_heads=None, target_return=None, dataset=None, dtype="f32", overwrite=False
):
    """Write the policy file for CORL's checkpoint; returns its config."""
    obj = load(checkpoint)
    sd = obj["model_state"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        fail(f"{checkpoint}: model_state is not a state_dict (a dict of tensors)")
    cfg_path = Path(config) if config else Path(checkpoint).with_name("config.yaml")
    if config and not cfg_path.exists():
        fail(f"--config {config} does not exist")
    cfg = read_config(cfg_path) if cfg_path.exists() else {}
    z = sizes(sd, cfg, num_heads, checkpoint, cfg_path)
    info = check_env_dims(env, z["state_dim"], z["act_dim"], checkpoint)
    env_name = str(cfg.get("env_name", ""))
    if env_name and not env_name.lower().startswith(env):
        fail(f"{cfg_path}: env_name {env_name!r} is not {env}; pass the --env the model was trained in")
    mean = vector(obj["state_mean"], "state_mean", z["state_dim"], checkpoint)
    std = vector(obj["state_std"], "state_std", z["state_dim"], checkpoint)
    reward_scale = float(cfg.get("reward_scale", DEFAULTS["reward_scale"]))
    max_action = float(cfg.get("max_action", DEFAULTS["max_action"]))
    if not reward_scale > 0:
        fail(f"{cfg_path}: reward_scale {reward_scale} is not positive")
    if not max_action > 0:
        fail(f"{cfg_path}: max_action {max_action} is not positive")
    if target_return is None:
        targets = cfg.get("target_returns")
        target_return = float(targets[0]) if targets else info["target_return"]
    d = load_env_dataset(dataset, env, z["state_dim"], z["act_dim"]) if dataset else None
    config = dict(
        arch="dt",
        conditioning="return_to_go",
        env=env,
        activation="gelu",  # nn.GELU(): exact
        max_action=max_action,
        target_return=float(target_return),
        return_scale=1.0 / reward_scale,
        **z,
    )
    where = f"config {cfg_path}" if cfg else "no config.yaml: CORL's defaults max_action 1, reward_scale 0.001"
    source = (
        f"CORL dt.py DecisionTransformer ({checkpoint}; {where}); growing window K={z['context_len']}, "
        f"reward_scale {reward_scale}, max_action {max_action}"
    )
    note = f"checkpoint {checkpoint}: its state_mean and state_std (the dataset's std + 1e-6)"
    weights = to_dt_layout(sd, z, checkpoint)
    return write_policy(
        out,
        weights,
        mean,
        std,
        config,
        source=source,
        normalisation_note=note,
        checkpoint=checkpoint,
        dataset=dataset,
        d=d,
        info=info,
        dtype=dtype,
        overwrite=overwrite,
    )
