"""The docs the exporter's behaviour is described in: the files they cite exist, and the policy
format's tables list every tensor and config field an export writes."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from cedm_export.data import save_dataset, synthetic_dataset
from cedm_export.dt import DecisionTransformer
from cedm_export.export import export
from safetensors import safe_open

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"


@pytest.mark.parametrize("doc", ["training.md", "format.md"])
def test_the_test_files_a_doc_cites_exist(doc):
    text = (DOCS / doc).read_text()
    cited = set(re.findall(r"`((?:[\w.-]+/)*tests/[\w/.-]+\.(?:py|rs))`", text))
    missing = sorted(p for p in cited if not (ROOT / p).is_file())
    assert not missing, f"docs/{doc} cites {missing}"


def trained_like_export(tmp_path, arch, cond_dim):
    """An export with what `train` adds (the held-out targets), the fullest file there is."""
    d = synthetic_dataset("hopper", seed=3, n_episodes=12, ep_len=30)
    ds = tmp_path / "d.safetensors"
    save_dataset(ds, *(d[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts")))
    sd = DecisionTransformer(11, 3, 16, 1, 1, 64, "relu", 20, 1000, cond_dim).state_dict()
    returns = np.array([d["rewards"][i * 30 : (i + 1) * 30].sum() for i in range(12)])
    order = [int(i) for i in np.argsort(returns)]
    training = dict(steps=1, seed=0, device="cpu", threads=1, bf16_autocast=True, wall_seconds=0.1, final_loss=0.5)
    training.update(heldout_best=order[::-1][:5], heldout_median=order[4:9])
    out = tmp_path / f"{arch}.safetensors"
    export(arch, None, ds, "hopper", out, state_dict={k: v.float() for k, v in sd.items()}, training=training)
    with safe_open(str(out), "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, json.loads(f.metadata()["config"])


def keys(obj, prefix=""):
    out = set()
    for k, v in obj.items():
        out.add(k)
        if isinstance(v, dict):
            out |= keys(v)
    return out


@pytest.mark.parametrize("arch, cond_dim", [("dt", 1), ("cedt", 30)])
def test_format_md_lists_every_tensor_and_config_field_an_export_writes(tmp_path, arch, cond_dim):
    text = (DOCS / "format.md").read_text()
    tensors, cfg = trained_like_export(tmp_path, arch, cond_dim)
    assert isinstance(tensors["cedm.heldout_features"], torch.Tensor)
    table = text.split("## Tensors", 1)[1].split("##", 1)[0]
    for name in sorted(k for k in tensors if k.startswith("cedm.")):
        assert f"`{name}`" in table, f"docs/format.md's tensor table lacks {name}"
    assert "`cedm.heldout_features` | F32 | `[10, T]`" in table
    metadata = text.split("## `__metadata__`", 1)[1].split("\n## ", 1)[0]
    for field in sorted(keys(cfg)):
        assert f"`{field}`" in metadata, f"docs/format.md's config section lacks {field}"
