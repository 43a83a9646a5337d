"""`biact experiment unimanual --set VARIANT.FIELD=VALUE`: parsed, checked against the model config before
anything runs, applied to the preset, and remembered by the run folder so that a resumed run cannot pool two
different models in one table."""

from __future__ import annotations

import json

import pytest

from biact.experiments.unimanual import settings as setting
from biact.experiments.unimanual.presets import PRESETS, VARIANTS
from common.errors import BiactError, ConfigError


def test_settings_reach_the_preset_steps_and_the_variants_overrides():
    fast = PRESETS["fast"]
    got = setting.parse(["biact.steps=8000", "biact.image_shift_px=4", "biact-noforce.lr_schedule=constant"],
                        VARIANTS)
    assert got == {"biact": {"steps": 8000, "image_shift_px": 4},
                   "biact-noforce": {"lr_schedule": "constant"}}
    p = setting.apply(fast, got)
    assert p.steps == {**fast.steps, "biact": 8000}
    assert p.overrides["biact"] == {"image_shift_px": 4}
    assert p.overrides["biact-noforce"] == {"lr_schedule": "constant"}
    assert p.overrides["lstm"] == fast.overrides["lstm"]  # untouched: the preset's own
    assert fast.steps["biact"] == 4000 and "biact" not in fast.overrides  # the preset itself is unchanged
    assert setting.describe(got) == ('biact.image_shift_px=4, biact.steps=8000, '
                                     'biact-noforce.lr_schedule="constant"')


@pytest.mark.parametrize(("item", "field", "why"), [
    ("biact.image_shift_px", "set", "VARIANT.FIELD=VALUE"),
    ("steps=10", "set", "VARIANT.FIELD=VALUE"),
    ("act.steps=10", "set", "unknown variant"),
    ("biact.stepz=10", "biact.stepz", "unknown field"),
    ("biact.steps=0", "biact.steps", "an integer >= 1"),
    ("biact.steps=1.5", "biact.steps", "an integer >= 1"),
    ("biact.image_shift_px=40", "biact", "image_shift_px"),  # more than a quarter of 64 px
    ("lstm.image_shift_px=2", "lstm", "recurrent"),
    ("biact.lr_schedule=sawtooth", "biact", "lr_schedule"),
])
def test_a_bad_setting_is_refused_naming_the_option_and_the_field(item, field, why):
    with pytest.raises(ConfigError) as exc:
        setting.apply(PRESETS["fast"], setting.parse([item], VARIANTS))
    assert exc.value.file == "--set" and exc.value.field == field and why in str(exc.value)


def test_a_run_folder_refuses_to_resume_with_other_settings(tmp_path):
    a = {"biact": {"image_shift_px": 4}}
    setting.remember(tmp_path / "run", a)
    assert json.loads((tmp_path / "run" / "settings.json").read_text()) == a
    setting.remember(tmp_path / "run", a)  # the same settings: resumes
    with pytest.raises(BiactError, match=r"settings.json: this run was made with --set biact.image_shift"):
        setting.remember(tmp_path / "run", {})
    # a folder trained before settings.json existed holds the preset's settings: none
    old = tmp_path / "old"
    (old / "checkpoints").mkdir(parents=True)
    with pytest.raises(BiactError, match=r"made with --set \(none\)"):
        setting.remember(old, a)
    setting.remember(old, {})
    assert json.loads((old / "settings.json").read_text()) == {}
