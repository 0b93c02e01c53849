"""The public API: the scripts of docs/usage.md run as they are written there."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import giftcli

ROOT = Path(__file__).resolve().parents[1]


def doc_scripts() -> list[str]:
    """The Python blocks of docs/usage.md marked ``<!-- api-script ... -->``, in order."""
    text = (ROOT / "docs" / "usage.md").read_text()
    return re.findall(r"<!-- api-script[^>]*-->\n```python\n(.*?)```", text, re.S)


def test_the_api_exports_what_a_script_uses():
    for name in giftcli.__all__:
        assert hasattr(giftcli, name), name
    assert giftcli.PRESETS[giftcli.DEFAULT_PRESET] == giftcli.ExtractSettings()  # the default
    assert giftcli.ExtractSettings().descriptor == "gift-xf-lite"
    assert {p.descriptor for p in giftcli.PRESETS.values()} <= set(giftcli.DESCRIPTORS)


def test_the_usage_scripts_run_as_written(tmp_path, monkeypatch, capsys):
    scripts = doc_scripts()
    assert len(scripts) == 2 and len(scripts[0].splitlines()) <= 16
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "demo_scene").symlink_to(ROOT / "benchmarks" / "demo_scene")
    monkeypatch.chdir(tmp_path)
    exec(compile(scripts[0], "docs/usage.md (pipeline)", "exec"), {})
    out = tmp_path / "results" / "api"
    for written in ("features.h5", "pairs.txt", "matches.h5", "database.db", "model/images.bin"):
        assert (out / written).is_file(), written
    first, second = capsys.readouterr().out.splitlines()
    assert first == "28 pairs, 8/8 images registered,"
    auc = float(re.match(r"pose AUC@10 ([\d.]+)%", second).group(1))
    assert auc > 90 and second.endswith("(results/api/pose/pose_summary.json)")

    exec(compile(scripts[1], "docs/usage.md (describe)", "exec"), {})
    assert capsys.readouterr().out.splitlines() == ["(500, 128)", "(1, 128)"]


def test_unknown_preset_and_missing_output_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown preset 'gift-9k'"):
        giftcli.extract(tmp_path, tmp_path / "f.h5", "gift-9k")
    with pytest.raises(ValueError, match="give an output"):
        giftcli.extract(tmp_path)
