"""The weights manifest: strict local loading, clear errors that name the path."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import describe, make_texture

from giftcli.model.descriptor_models import build_model
from giftcli.model.registry import architecture
from giftcli.model.weights import (
    WEIGHTS_ENV,
    WeightsError,
    load_model,
    read_manifest,
    register_weights,
    sha256_file,
    weights_dir,
)


@pytest.fixture
def weights_copy(random_weights_dir: Path, tmp_path: Path) -> Path:
    """A private copy of the random weights folder that a test may damage."""
    return Path(shutil.copytree(random_weights_dir, tmp_path / "weights"))


def edit_manifest(directory: Path, name: str, **changes) -> None:
    manifest = read_manifest(directory)
    manifest[name].update(changes)
    (directory / "manifest.json").write_text(json.dumps(manifest))


def test_register_and_load_round_trip(tmp_path):
    torch.manual_seed(5)
    model = build_model(architecture("gift-r"))
    path = tmp_path / "w" / "gift-r.pt"
    digest = register_weights("gift-r", model, path, {"steps": 3})
    entry = read_manifest(path.parent)["gift-r"]
    assert entry == {
        "file": "gift-r.pt",
        "sha256": digest,
        "settings": architecture("gift-r").to_dict(),
        "trained": {"steps": 3},
    }
    assert sha256_file(path) == digest
    loaded, loaded_digest = load_model("gift-r", directory=path.parent)
    assert loaded_digest == digest and not loaded.training
    assert loaded.settings == architecture("gift-r")
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, rtol=0, atol=0)
    image, kp = make_texture(64, 96), np.array([[30.0, 40.0], [70.0, 20.0]])
    np.testing.assert_array_equal(describe(loaded, image, kp), describe(model.eval(), image, kp))


def test_a_centre_share_is_stored_and_loaded(tmp_path):
    settings = replace(architecture("gift-dw"), centre_share=0.25)
    torch.manual_seed(5)
    model = build_model(settings)
    path = tmp_path / "gift-dw.pt"
    register_weights("gift-dw", model, path)
    assert read_manifest(tmp_path)["gift-dw"]["settings"]["centre_share"] == 0.25
    assert "centre_share" not in architecture("gift-dw").to_dict()  # older manifests
    loaded, _ = load_model("gift-dw", directory=tmp_path)
    assert loaded.settings == settings and loaded.dim == 32 + 128
    image, kp = make_texture(64, 96), np.array([[30.0, 40.0], [70.0, 20.0]])
    np.testing.assert_array_equal(describe(loaded, image, kp), describe(model.eval(), image, kp))


def test_register_keeps_other_entries(tmp_path):
    for name in ("gift", "vcnn"):
        register_weights(name, build_model(architecture(name)), tmp_path / f"{name}.pt")
    assert sorted(read_manifest(tmp_path)) == ["gift", "vcnn"]


def test_unknown_name(random_weights_dir):
    with pytest.raises(WeightsError, match=r"unknown model 'gift-x'.*'gift-r'"):
        load_model("gift-x", directory=random_weights_dir)


def test_no_entry_says_how_to_train(tmp_path):
    with pytest.raises(WeightsError) as info:
        load_model("gift", directory=tmp_path)
    message = str(info.value)
    assert str(tmp_path / "manifest.json") in message
    assert "gift train" in message and WEIGHTS_ENV in message


def test_missing_file(weights_copy):
    (weights_copy / "gift.pt").unlink()
    with pytest.raises(WeightsError, match="missing") as info:
        load_model("gift", directory=weights_copy)
    assert str(weights_copy / "gift.pt") in str(info.value)


def test_sha_mismatch(weights_copy):
    path = weights_copy / "gift.pt"
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF
    path.write_bytes(bytes(data))
    expected = read_manifest(weights_copy)["gift"]["sha256"]
    with pytest.raises(WeightsError, match="does not match") as info:
        load_model("gift", directory=weights_copy)
    assert str(path) in str(info.value) and expected in str(info.value)


def test_wrong_architecture(weights_copy):
    # The manifest says gift, the file holds a vcnn state dict (right sha, wrong keys/shapes).
    edit_manifest(
        weights_copy,
        "gift",
        file="vcnn.pt",
        sha256=sha256_file(weights_copy / "vcnn.pt"),
    )
    with pytest.raises(WeightsError, match="cannot load weights for 'gift'") as info:
        load_model("gift", directory=weights_copy)
    assert str(weights_copy / "vcnn.pt") in str(info.value)


@pytest.mark.parametrize("change", ["extra", "missing", "shape"])
def test_state_dict_mismatch(weights_copy, change):
    state = torch.load(weights_copy / "gift.pt", weights_only=True)
    if change == "extra":
        state["embedder.extra"] = torch.zeros(1)
    elif change == "missing":
        state.pop(next(iter(state)))
    else:
        key = next(iter(state))
        state[key] = torch.zeros(1)
    path = weights_copy / "gift.pt"
    torch.save(state, path)
    edit_manifest(weights_copy, "gift", sha256=sha256_file(path))
    with pytest.raises(WeightsError, match="cannot load weights") as info:
        load_model("gift", directory=weights_copy)
    assert str(path) in str(info.value)


class _Payload:
    """Unpickling this would create a file: what ``weights_only=True`` must refuse."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickled_code_is_refused(weights_copy, tmp_path):
    marker = tmp_path / "executed"
    path = weights_copy / "gift.pt"
    state = torch.load(path, weights_only=True)
    state["payload"] = _Payload(marker)
    torch.save(state, path)
    edit_manifest(weights_copy, "gift", sha256=sha256_file(path))
    with pytest.raises(WeightsError, match="cannot load weights") as info:
        load_model("gift", directory=weights_copy)
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_bad_manifest_json(tmp_path):
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(WeightsError, match="not valid JSON") as info:
        load_model("gift", directory=tmp_path)
    assert str(tmp_path / "manifest.json") in str(info.value)


def test_weights_dir_from_environment(monkeypatch, random_weights_dir):
    monkeypatch.setenv(WEIGHTS_ENV, str(random_weights_dir))
    assert weights_dir() == random_weights_dir
    model, digest = load_model("vcnn")
    assert digest == read_manifest(random_weights_dir)["vcnn"]["sha256"]
    monkeypatch.delenv(WEIGHTS_ENV)
    assert (weights_dir() / "manifest.json").is_file()  # the shipped manifest


def test_manifest_settings_that_differ_from_the_architecture_are_said(weights_copy, caplog):
    """Weights trained with other settings (here gift-dw before interpolated windows) are
    built as their manifest says, and the load says how they differ from the table."""
    from dataclasses import replace

    old = replace(
        architecture("gift-dw"),
        window=replace(architecture("gift-dw").window, interpolate=False),
    )
    register_weights("gift-dw", build_model(old), weights_copy / "old-dw.pt")
    with caplog.at_level("WARNING", logger="giftcli"):
        model, _ = load_model("gift-dw", directory=weights_copy)
    assert model.settings == old
    assert "gift-dw was trained with other settings" in caplog.text
    assert "window.interpolate=False (not True)" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="giftcli"):
        load_model("gift", directory=weights_copy)
    assert caplog.text == ""  # settings as in the table: nothing to say
