"""The descriptor registry (giftcli/model/registry.py) is the one table of descriptors:
every spec complete, every reader of names reading it, no name spelled out elsewhere, and
a new descriptor on an existing architecture one entry."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import giftcli
from giftcli.cli.extract import extract
from giftcli.features.descriptors import load_descriptor
from giftcli.features.memory_guard import DescribeCost
from giftcli.features.presets import PRESETS
from giftcli.model import registry
from giftcli.model.model_settings import ModelSettings
from giftcli.model.registry import (
    DESCRIPTORS,
    LEARNED,
    REGISTRY,
    SIFT_PEER,
    TRAINABLE,
    XFEAT_PEER,
    DescriptorSpec,
)
from giftcli.model.weights import read_manifest, settings_differences, weights_dir

PACKAGE = Path(giftcli.__file__).parent


@pytest.mark.parametrize("name", DESCRIPTORS)
def test_every_spec_is_complete(name):
    """(That each one loads and computes: tests/test_descriptor_reference.py.)"""
    spec = REGISTRY[name]
    assert spec.name == name and spec.summary and "\n" not in spec.summary
    assert spec.family in (LEARNED, XFEAT_PEER, SIFT_PEER)
    assert spec.bytes_per_megapixel > 0 and spec.bytes_per_keypoint > 0
    assert (spec.family == LEARNED) == (spec.architecture is not None)
    trained_here = spec.architecture is not None and spec.architecture.own_weights
    assert trained_here == (spec.weights is not None)
    shipped = read_manifest(weights_dir())
    assert set(spec.weights_entries()) <= set(shipped), "weights the manifest lacks"
    if spec.trainable:  # the shipped file was trained as the registry says
        found = ModelSettings.from_dict(shipped[name]["settings"])
        assert settings_differences(spec.architecture, found) == []
    assert f"{name}-dog-4k" in PRESETS and PRESETS[f"{name}-dog-4k"].descriptor == name


def test_the_commands_offer_the_registry():
    option = next(p for p in extract.params if p.name == "descriptor")
    assert tuple(option.type.choices) == DESCRIPTORS
    assert set(TRAINABLE) == {n for n, s in REGISTRY.items() if s.weights == n}
    assert {s.descriptor for s in PRESETS.values()} == set(DESCRIPTORS)


def _string_literals(path: Path) -> set[str]:
    """The string constants of a module, docstrings left out."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return {
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
        if id(node) not in docstrings
    }


def test_no_descriptor_name_is_spelled_out_in_more_than_two_modules():
    where: dict[str, list[str]] = {name: [] for name in DESCRIPTORS}
    for path in sorted(PACKAGE.rglob("*.py")):
        for name in set(DESCRIPTORS) & _string_literals(path):
            where[name].append(str(path.relative_to(PACKAGE)))
    assert {name: modules for name, modules in where.items() if len(modules) > 2} == {}


def test_a_new_descriptor_on_an_existing_architecture_is_one_entry(monkeypatch, texture):
    """An upright reading of gift-xf's weights, added as one spec: it loads, describes,
    is costed by the memory guard and ships the weights a worker needs."""
    base = REGISTRY["gift-xf"]
    spec = DescriptorSpec(
        "gift-xf-upright",
        "gift-xf read upright",
        LEARNED,
        base.bytes_per_megapixel,
        base.bytes_per_keypoint,
        base.architecture,
        "gift-xf",
        window_mode="scale",
    )
    monkeypatch.setitem(registry.REGISTRY, spec.name, spec)
    descriptor = load_descriptor(spec.name, "cpu", precision="fp32")
    xy = np.array([[60.0, 50.0], [200.0, 120.0]], np.float32)
    out = descriptor.describe(texture, xy)
    assert out.shape == (2, 256) and np.allclose(np.linalg.norm(out, axis=1), 1, atol=1e-5)
    assert descriptor.model.settings.window.mode == "scale"
    assert DescribeCost(spec.name, max_keypoints=100).estimate(640, 480) > 0
    assert spec.weights_entries() == ("gift-xf", "xfeat")
    assert not spec.trainable
