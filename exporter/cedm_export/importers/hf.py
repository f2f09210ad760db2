"""`import-hf`: a Hugging Face transformers `DecisionTransformerModel` folder, as
`save_pretrained` writes it (`config.json` and `model.safetensors`, or its shards, or an older
`pytorch_model.bin`), to a cedm policy file.

What the model computes (transformers 5.23.0, `models/decision_transformer/`): each token is
`Linear(x) + embed_timestep[t]`, all three kinds go through `embed_ln`; the GPT-2 encoder then
adds `wpe[position_ids]` with position ids all zero, so every token gets the same `wpe[0]`
after `embed_ln`, which is folded here into `embed_ln.bias` (`LN(x) + p = w xhat + (b + p)`);
the blocks are GPT-2's (`Conv1D` weights stored `[in, out]`, the DT layout already) with
`activation_function`, `ln_f`, then `predict_action` (Linear, then Tanh if `action_tanh`). The
model normalises nothing: the blog's loop feeds `(s - mean) / std` of the dataset and the
return-to-go divided by 1000, left-pads the window with zeros and masks the padding with
`attention_mask`, whose weights are exactly zero, so the policy file's DT (which runs the real
tokens only) is the same function.

Read from the folder: every size (from the config, checked against the tensors' shapes), the
heads, the activation, `action_tanh`. Not in the folder, so given here: the normalisation
(`--dataset` or `--state-mean`/`--state-std`), the target and scale of the return-to-go, and
the context length `K` (the blog's 20 unless the config records `max_length`).
"""

import json
from pathlib import Path

import torch

from .policy import (
    check_env_dims,
    dataset_normalisation,
    fail,
    load_env_dataset,
    read_vector,
    write_policy,
)

# the blog's activation names -> the policy file's (HF `ACT2FN`); gelu_pytorch_tanh is the
# same tanh formula as gelu_new, computed by torch
ACTIVATIONS = {"relu": "relu", "gelu": "gelu", "gelu_new": "gelu_new", "gelu_pytorch_tanh": "gelu_new"}


def read_config(folder):
    p = Path(folder)
    if not p.is_dir():
        fail(
            f"{folder} is not a folder; give the folder `model.save_pretrained(DIR)` wrote "
            "(config.json, model.safetensors)"
        )
    cfg_path = p / "config.json"
    if not cfg_path.exists():
        fail(f"{folder} has no config.json: not a `save_pretrained` folder of a DecisionTransformerModel")
    try:
        cfg = json.loads(cfg_path.read_text())
    except ValueError as e:
        fail(f"{cfg_path} is not JSON ({e}); it should be the config `save_pretrained` wrote")
    if cfg.get("model_type") != "decision_transformer":
        fail(
            f"{cfg_path}: model_type is {cfg.get('model_type')!r}, not 'decision_transformer': this folder is not "
            "a Hugging Face DecisionTransformerModel (for a CORL checkpoint use import-corl; for kzl's layout, export)"
        )
    return cfg


def read_weights(folder):
    """The state dict of the folder, from model.safetensors, its index's shards, or pytorch_model.bin."""
    from safetensors.torch import load_file

    p = Path(folder)
    try:
        if (p / "model.safetensors").exists():
            return load_file(str(p / "model.safetensors"))
        if (p / "model.safetensors.index.json").exists():
            index = json.loads((p / "model.safetensors.index.json").read_text())
            sd = {}
            for shard in sorted(set(index["weight_map"].values())):
                sd.update(load_file(str(p / shard)))
            return sd
        if (p / "pytorch_model.bin").exists():
            return torch.load(str(p / "pytorch_model.bin"), map_location="cpu", weights_only=True)
    except Exception as e:  # safetensors and torch raise several types for a bad file
        fail(f"cannot read the weights in {folder}: {e}; re-save the model with save_pretrained")
    fail(f"{folder} has config.json but no model.safetensors (or pytorch_model.bin): re-save it with save_pretrained")


def sizes(cfg, sd, folder):
    """The sizes the config gives, each checked against the tensors' shapes; a contradiction
    names the config field."""

    def need(key):
        if key not in cfg:
            fail(f"{folder}/config.json has no '{key}'; it is not a complete DecisionTransformerConfig")
        return cfg[key]

    def shape(name):
        if name not in sd:
            fail(f"{folder} has no tensor '{name}': not a DecisionTransformerModel's weights")
        return tuple(sd[name].shape)

    h, s, a = need("hidden_size"), need("state_dim"), need("act_dim")
    n_layer, n_head, t_ep = need("n_layer"), need("n_head"), need("max_ep_len")
    inner = cfg.get("n_inner") or 4 * h
    found = {
        "hidden_size": shape("embed_ln.weight")[0],
        "state_dim": shape("embed_state.weight")[1],
        "act_dim": shape("embed_action.weight")[1],
        "max_ep_len": shape("embed_timestep.weight")[0],
        "n_inner": shape("encoder.h.0.mlp.c_fc.weight")[1],
    }
    n_found = 0
    while f"encoder.h.{n_found}.ln_1.weight" in sd:
        n_found += 1
    found["n_layer"] = n_found
    for key, want in (
        ("hidden_size", h),
        ("state_dim", s),
        ("act_dim", a),
        ("max_ep_len", t_ep),
        ("n_inner", inner),
        ("n_layer", n_layer),
    ):
        if found[key] != want:
            fail(
                f"{folder}: config.json says {key} = {want} but the weights have {found[key]}; the config does not "
                "belong to these weights"
            )
    if n_head < 1 or h % n_head:
        fail(f"{folder}/config.json: n_head {n_head} does not divide hidden_size {h}")
    return dict(hidden_size=h, state_dim=s, act_dim=a, n_layer=n_layer, n_head=n_head, n_inner=inner, max_ep_len=t_ep)


def check_options(cfg, folder):
    """The config fields that change the forward; the ones the policy file's DT has not are refused."""
    act = cfg.get("activation_function", "relu")
    if act not in ACTIVATIONS:
        fail(f"{folder}/config.json: activation_function {act!r} is not one cedm runs ({', '.join(ACTIVATIONS)})")
    eps = cfg.get("layer_norm_epsilon", 1e-5)
    if eps != 1e-5:
        fail(f"{folder}/config.json: layer_norm_epsilon {eps} is not 1e-5, the only LayerNorm eps cedm's DT has")
    for key, want in (
        ("scale_attn_weights", True),
        ("scale_attn_by_inverse_layer_idx", False),
        ("add_cross_attention", False),
    ):
        if cfg.get(key, want) != want:
            fail(f"{folder}/config.json: {key} is {cfg.get(key)}, cedm's DT runs only {key} = {want}")
    return ACTIVATIONS[act], bool(cfg.get("action_tanh", True))


def expected_shapes(z):
    h, s, a, inner = z["hidden_size"], z["state_dim"], z["act_dim"], z["n_inner"]
    want = {
        "embed_timestep.weight": (z["max_ep_len"], h),
        "embed_return.weight": (h, 1),
        "embed_return.bias": (h,),
        "embed_state.weight": (h, s),
        "embed_state.bias": (h,),
        "embed_action.weight": (h, a),
        "embed_action.bias": (h,),
        "embed_ln.weight": (h,),
        "embed_ln.bias": (h,),
        "predict_state.weight": (s, h),
        "predict_state.bias": (s,),
        "predict_action.0.weight": (a, h),
        "predict_action.0.bias": (a,),
        "predict_return.weight": (1, h),
        "predict_return.bias": (1,),
        "encoder.ln_f.weight": (h,),
        "encoder.ln_f.bias": (h,),
    }
    for i in range(z["n_layer"]):
        b = f"encoder.h.{i}."
        want.update(
            {
                b + "ln_1.weight": (h,),
                b + "ln_1.bias": (h,),
                b + "ln_2.weight": (h,),
                b + "ln_2.bias": (h,),
                b + "attn.c_attn.weight": (h, 3 * h),
                b + "attn.c_attn.bias": (3 * h,),
                b + "attn.c_proj.weight": (h, h),
                b + "attn.c_proj.bias": (h,),
                b + "mlp.c_fc.weight": (h, inner),
                b + "mlp.c_fc.bias": (inner,),
                b + "mlp.c_proj.weight": (inner, h),
                b + "mlp.c_proj.bias": (h,),
            }
        )
    return want


def to_dt_layout(sd, z, folder):
    """HF names -> the policy file's DT names, in one place: `encoder.` is `transformer.`, the
    Conv1D weights stay `[in, out]`, `wpe[0]` is folded into `embed_ln.bias`, `wte` (never read:
    the encoder gets embeddings) is dropped."""
    want = expected_shapes(z)
    for k, shp in want.items():
        if k not in sd:
            fail(f"{folder} has no tensor '{k}' (n_layer {z['n_layer']}): not a whole DecisionTransformerModel")
        if tuple(sd[k].shape) != shp:
            fail(f"{folder}: tensor '{k}' has shape {list(sd[k].shape)}, the config implies {list(shp)}")
    if "encoder.wpe.weight" not in sd or sd["encoder.wpe.weight"].shape[1:] != (z["hidden_size"],):
        fail(f"{folder} has no encoder.wpe.weight of width {z['hidden_size']}: not a DecisionTransformerModel")
    extra = sorted(set(sd) - set(want) - {"encoder.wpe.weight", "encoder.wte.weight"})
    if extra:
        fail(f"{folder} has tensors a DecisionTransformerModel of this config does not: {', '.join(extra[:5])}")
    out = {}
    for k in want:
        v = sd[k].float()
        out["transformer." + k[len("encoder.") :] if k.startswith("encoder.") else k] = v
    out["embed_ln.bias"] = out["embed_ln.bias"] + sd["encoder.wpe.weight"][0].float()  # the folded wpe[0]
    return out


def import_hf(
    folder,
    env,
    out,
    *,
    dataset=None,
    state_mean=None,
    state_std=None,
    target_return=None,
    return_scale=None,
    context_len=None,
    dtype="f32",
    overwrite=False,
):
    """Write the policy file for the HF folder; returns its config."""
    cfg = read_config(folder)
    sd = read_weights(folder)
    z = sizes(cfg, sd, folder)
    activation, action_tanh = check_options(cfg, folder)
    info = check_env_dims(env, z["state_dim"], z["act_dim"], f"{folder}/config.json")
    k_cfg = cfg.get("max_length")
    if context_len is None:
        context_len = int(k_cfg) if k_cfg else 20
    elif k_cfg and int(k_cfg) != context_len:
        fail(f"--context-len {context_len} contradicts {folder}/config.json's max_length {k_cfg}; drop the flag")
    d = None
    if dataset is not None:
        if state_mean is not None or state_std is not None:
            fail("give the normalisation once: --dataset, or --state-mean and --state-std, not both")
        d = load_env_dataset(dataset, env, z["state_dim"], z["act_dim"])
        mean, std, note = dataset_normalisation(d, dataset)
    elif state_mean is not None and state_std is not None:
        mean = read_vector(state_mean, "--state-mean", z["state_dim"])
        std = read_vector(state_std, "--state-std", z["state_dim"])
        note = f"given: --state-mean {state_mean}, --state-std {state_std}"
    else:
        fail(
            "the model normalises nothing and its folder holds no normalisation: give --dataset (the training "
            "data; mean and std + 1e-6 as the blog's collator) or --state-mean FILE and --state-std FILE"
        )
    config = dict(
        arch="dt",
        conditioning="return_to_go",
        env=env,
        context_len=context_len,
        activation=activation,
        action_tanh=action_tanh,
        target_return=float(target_return if target_return is not None else info["target_return"]),
        return_scale=float(return_scale if return_scale is not None else info["return_scale"]),
        **z,
    )
    version = cfg.get("transformers_version", "unknown")
    source = (
        f"Hugging Face transformers {version} DecisionTransformerModel ({folder}); wpe[0] folded into "
        f"embed_ln.bias; window K={context_len}"
    )
    weights = to_dt_layout(sd, z, folder)
    return write_policy(
        out,
        weights,
        mean,
        std,
        config,
        source=source,
        normalisation_note=note,
        checkpoint=folder,
        dataset=dataset,
        d=d,
        info=info,
        dtype=dtype,
        overwrite=overwrite,
    )
