"""`--set VARIANT.FIELD=VALUE`: one variant's model or training setting over the preset's, for ablations run
through the whole experiment (record, train, select, test, report) instead of by hand.

FIELD is a BiActConfig field (policy_server/configuration_biact.py: image_shift_px, kl_weight, lr,
chunk_size ...) or `steps` (optimizer steps; the LSTM's truncated-BPTT windows). VALUE is JSON (4, 1e-4,
true, "cosine"); anything that is not JSON is taken as a string. Each setting is checked by building the
variant's config with it, so an unknown field or an impossible value is refused before anything runs.

A run folder remembers its settings (DIR/settings.json, written on the folder's first run, whatever its
stages): a run resumed with other settings would pool checkpoints of two different models in one table, so it
is refused, naming the file. The log and the table's header state the settings; no settings means the preset,
as chosen a priori (presets.py).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from biact.experiments.unimanual.protocol import write_json
from common.errors import BiactError, ConfigError

SETTINGS_FILE = "settings.json"


def parse(items: list[str], variants: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """{variant: {field: value}} of the --set items, each checked for its form and its variant."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        variant, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ConfigError("--set", "set", f"got {item!r}", "VARIANT.FIELD=VALUE, e.g. biact.steps=8000")
        if variant not in variants:
            raise ConfigError("--set", "set", f"{item!r}: unknown variant {variant!r}", ", ".join(variants))
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw.strip()
        out.setdefault(variant, {})[name.strip()] = value
    return out


def apply(preset: Any, settings: dict[str, dict[str, Any]]) -> Any:
    """The preset with the settings in its steps and per-variant overrides; each checked by building the
    variant's model config (ConfigError naming --set, the field and why)."""
    from policy_server.configuration_biact import BiActConfig

    fields = {f.name for f in dataclasses.fields(BiActConfig)} - {"variant", "preset", "arms", "joints",
                                                                    "cameras"}
    steps, overrides = dict(preset.steps), {v: dict(o) for v, o in preset.overrides.items()}
    for variant, items in settings.items():
        for name, value in items.items():
            if name == "steps":
                if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                    raise ConfigError("--set", f"{variant}.steps", f"got {value!r}", "an integer >= 1")
                steps[variant] = value
            elif name in fields:
                overrides.setdefault(variant, {})[name] = value
            else:
                raise ConfigError("--set", f"{variant}.{name}", "unknown field",
                                  "steps or a BiActConfig field (policy_server/configuration_biact.py)")
        try:
            BiActConfig.from_preset(preset.model_preset, **{"image_size": preset.image_size,
                                                            **overrides.get(variant, {})}, variant=variant)
        except (TypeError, ValueError) as exc:
            raise ConfigError("--set", variant, str(exc), "values the model config accepts") from None
    return dataclasses.replace(preset, steps=steps, overrides=overrides)


def describe(settings: dict[str, dict[str, Any]]) -> str:
    """'biact.steps=8000, biact.image_shift_px=4', or '' for none."""
    return ", ".join(f"{v}.{k}={json.dumps(x)}" for v, items in sorted(settings.items())
                     for k, x in sorted(items.items()))


def remember(out: Path, settings: dict[str, dict[str, Any]]) -> None:
    """Write DIR/settings.json on a folder's first run; refuse settings that differ from those it holds. A
    folder with checkpoints from before this file existed holds the preset's (none)."""
    path = out / SETTINGS_FILE
    old: Any = None
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError as exc:
            raise BiactError(f"{path}: not readable JSON ({exc})") from None
    elif (out / "checkpoints").is_dir():
        old = {}
    if old is not None and old != settings:
        raise BiactError(f"{path}: this run was made with --set {describe(old) or '(none)'}, not "
                         f"{describe(settings) or '(none)'}: give the same settings or another --out")
    if not path.is_file():
        write_json(path, settings)  # atomic: a crash here cannot leave a half file that refuses every resume
