"""Checkpoints: a folder that loads without unpickling anything (DESIGN.md 8, "Checkpoint").

    CKPT/
      model.safetensors        weights + normalization buffers; header metadata carries config_sha256
      config.json              everything to rebuild the policy and check observations, plus weights_sha256
      train_state/             for --resume: model.safetensors (last step), optimizer.safetensors, state.json
      loss_curve.png, train_log.json

Tampering with either file is detected: config.json holds the sha256 of model.safetensors, and the safetensors
header holds the sha256 of config.json's content (canonical JSON, without the weights hash, which cannot hash
itself). A mismatch raises CheckpointError naming the file.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from common.errors import BiactError
from policy_server.configuration_biact import BiActConfig
from policy_server.variants import get_variant

log = logging.getLogger(__name__)

FORMAT = "biact-checkpoint"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"


class CheckpointError(BiactError):
    """A checkpoint is missing, malformed or was modified after it was written."""


def software_version() -> str:
    try:
        return importlib.metadata.version("biact")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _canonical(body: dict[str, Any]) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def save_checkpoint(folder: Path, policy: torch.nn.Module, *, training: dict[str, Any] | None = None) -> Path:
    """Write model.safetensors and config.json for `policy` (a BiActPolicy or LstmPolicy) into folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg: BiActConfig = policy.cfg  # type: ignore[assignment]
    body = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software_version": software_version(),
        "variant": cfg.variant,
        "fields": list(cfg.out_fields),
        "exec_mode": get_variant(cfg.variant).exec_mode,
        # how its chunks are meant to be executed (policy_server.variants.Execution): eval and serve default
        # to it; a recurrent model must be stepped at the rate it was trained at
        "execution": get_variant(cfg.variant).execution.to_dict(),
        "recurrent": get_variant(cfg.variant).recurrent,
        "policy": cfg.to_dict(),
        "robot": {
            "arms": cfg.arms,
            "joints_per_arm": {a: cfg.joints_of(a) for a in cfg.arms},
            "cameras": cfg.cameras,
            "image_size": list(cfg.image_size),
            "state_dim": cfg.state_dim,
            "action_dim": cfg.action_dim,
            "chunk_size": cfg.chunk_size,
            "dt_ns": cfg.dt_ns,
        },
        "normalization": {"state": policy.state_norm.stats(), "action": policy.action_norm.stats()},
        "training": training or {},
    }
    config_sha = hashlib.sha256(_canonical(body)).hexdigest()
    tmp = folder / (WEIGHTS + ".tmp")
    save_file(_tensors(policy), str(tmp), metadata={"format": FORMAT, "config_sha256": config_sha})
    tmp.replace(folder / WEIGHTS)  # atomic: a crash never leaves a half-written weights file
    body["weights_sha256"] = file_sha256(folder / WEIGHTS)
    tmp_cfg = folder / (CONFIG + ".tmp")
    tmp_cfg.write_text(json.dumps(body, indent=1, allow_nan=False))
    tmp_cfg.replace(folder / CONFIG)
    return folder


def read_config(folder: Path) -> dict[str, Any]:
    """config.json of a checkpoint, verified against model.safetensors both ways. Raises CheckpointError."""
    folder = Path(folder)
    cfg_path, w_path = folder / CONFIG, folder / WEIGHTS
    for p in (cfg_path, w_path):
        if not p.is_file():
            raise CheckpointError(f"{p}: missing (a checkpoint folder holds {CONFIG} and {WEIGHTS})")
    try:
        body = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{cfg_path}: not valid JSON ({exc})") from exc
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise CheckpointError(f"{cfg_path}: not a {FORMAT} config")
    if body.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{cfg_path}: format_version {body.get('format_version')!r}, this software reads {FORMAT_VERSION}"
        )
    want = body.pop("weights_sha256", None)
    got = file_sha256(w_path)
    if want != got:
        raise CheckpointError(
            f"{w_path}: sha256 {got[:16]}... does not match config.json's weights_sha256 "
            f"{str(want)[:16]}...: the weights were modified or replaced"
        )
    try:
        with safe_open(str(w_path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:
        raise CheckpointError(f"{w_path}: unreadable safetensors file ({exc})") from exc
    if meta.get("config_sha256") != hashlib.sha256(_canonical(body)).hexdigest():
        raise CheckpointError(
            f"{cfg_path}: content does not match the config hash stored in {WEIGHTS}: "
            "config.json was edited after the checkpoint was written"
        )
    body["weights_sha256"] = want
    return body


def load_policy(folder: Path, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild and load a policy (eval mode) from a verified checkpoint. Never unpickles."""
    body = read_config(folder)
    try:
        cfg = BiActConfig.from_dict(body["policy"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{Path(folder) / CONFIG}: field 'policy': {exc}") from exc
    policy = get_variant(cfg.variant).load_class()(cfg, load_pretrained=False)
    state = load_file(str(Path(folder) / WEIGHTS))
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{Path(folder) / WEIGHTS}: tensors do not fit the config "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    return policy.to(device).eval(), body


def model_id(body: dict[str, Any]) -> str:
    """Short checkpoint id for ActionChunk.model: variant + the first 12 hex digits of the weights hash."""
    return f"{body['variant']}@{body['weights_sha256'][:12]}"


# --- train state (resume) ---


def _flatten_optimizer(sd: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, st in sd["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"state.{idx}.{name}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[name] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = v
    for idx, d in meta.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(d)
    return {"state": state, "param_groups": meta["param_groups"]}


def save_train_state(
    folder: Path, policy: torch.nn.Module, optimizer: torch.optim.Optimizer, state: dict[str, Any]
) -> None:
    """The last step's weights, optimizer and loop state (json), for --resume."""
    d = Path(folder) / "train_state"
    d.mkdir(parents=True, exist_ok=True)
    save_file(_tensors(policy), str(d / "model.safetensors.tmp"))
    (d / "model.safetensors.tmp").replace(d / "model.safetensors")
    tensors, meta = _flatten_optimizer(optimizer.state_dict())
    tensors["rng.torch"] = torch.get_rng_state()
    save_file(tensors, str(d / "optimizer.safetensors.tmp"))
    (d / "optimizer.safetensors.tmp").replace(d / "optimizer.safetensors")
    (d / "state.json.tmp").write_text(json.dumps({**state, "optimizer": meta}, indent=1))
    (d / "state.json.tmp").replace(d / "state.json")


def load_train_state(
    folder: Path, policy: torch.nn.Module, optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    d = Path(folder) / "train_state"
    if not (d / "state.json").is_file():
        raise CheckpointError(f"{d}: no train state to resume from")
    meta = json.loads((d / "state.json").read_text())
    policy.load_state_dict(load_file(str(d / "model.safetensors")))
    tensors = load_file(str(d / "optimizer.safetensors"))
    rng = tensors.pop("rng.torch")
    optimizer.load_state_dict(_unflatten_optimizer(tensors, meta.pop("optimizer")))
    torch.set_rng_state(rng)
    return meta
