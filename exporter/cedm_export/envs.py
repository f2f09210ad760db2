"""Per-environment facts the exporter needs (D4RL / Gymnasium v4, see docs/format.md)."""

from .errors import CedmError

ENVS = {
    # name: state_dim, act_dim, x-velocity observation index, DT eval target, scale
    "hopper": dict(state_dim=11, act_dim=3, feature_index=5, target_return=3600.0, return_scale=1000.0),
    "halfcheetah": dict(state_dim=17, act_dim=6, feature_index=8, target_return=12000.0, return_scale=1000.0),
    "walker2d": dict(state_dim=17, act_dim=6, feature_index=8, target_return=5000.0, return_scale=1000.0),
}


def env_info(name: str) -> dict:
    try:
        return ENVS[name]
    except KeyError:
        raise CedmError(f"unknown env {name!r}; choose one of {', '.join(ENVS)}") from None
