"""The descriptors gift offers, one :class:`DescriptorSpec` each: the one table that the
name list, ``--descriptor``'s choices and help, the presets, the memory guard, the
weights a model loads and a cluster worker ships, ``gift train``'s models and the
descriptor builder (:func:`giftcli.features.descriptors.load_descriptor`) read.

A new descriptor on an existing architecture is one entry here plus its weights in the
manifest (``gift train ... --model NAME`` writes them).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .group_sampling import GIFT_GRID, GIFT_R_GRID, GroupGrid
from .group_windows import GroupWindow
from .keypoint_patches import PatchReading
from .model_settings import GROUP_KIND, PLAIN_KIND, ModelSettings
from .xfeat import DESCRIPTOR_BLOCKS as XFEAT_BLOCKS
from .xfeat import XFEAT

LEARNED, XFEAT_PEER, SIFT_PEER = "learned", XFEAT, "sift"
"""How a descriptor is computed: a model of :mod:`giftcli.model.descriptor_models` with
weights from the manifest, XFeat's published network, or OpenCV's SIFT."""


@dataclass(frozen=True)
class DescriptorSpec:
    """One descriptor: what it is, how it is built, what it costs.

    ``architecture`` is the model of a learned descriptor; ``weights`` the manifest entry
    it loads (its own name, or, for a *reading*, the model whose weights it reads with
    another ``window_mode``; None where nothing of it is trained here). The costs are
    the memory the guard reserves (:mod:`giftcli.features.memory_guard`: peak bytes per
    megapixel described, per keypoint). The architectures: ``gift-dw`` has half-octave
    levels, a window spanning 2 octaves of an 11-level pyramid (1 .. 1/32); ``gift-xf``
    the same group on XFeat's pretrained descriptor map, read with its keypoint's group
    element (centre) and on keypoint patches, with group CNNs; ``gift-xf-fast`` that patch
    and centre without the group CNNs, on 4 quarter turns instead of 8 eighth turns, the
    centre read at two reference sizes (3 and 6 px) on the same warps; ``gift-xf-lite``
    ``gift-xf-fast`` on 32 px patches of the same extent, read by a copy of XFeat's network
    distilled toward the published one's features on the 64 px patches, XFeat run on every
    other level of the warps' pyramid (the levels between filled in); ``gift-xf-s`` that
    group upright, its patches read by a backbone distilled for upright patches, and
    XFeat's own feature beside them (the shares chosen on the validation splits).
    ``compare`` marks the descriptors ``gift bench`` runs by default.
    """

    name: str
    summary: str
    family: str
    bytes_per_megapixel: float
    bytes_per_keypoint: float
    architecture: ModelSettings | None = None
    weights: str | None = None
    window_mode: str | None = None
    compare: bool = False

    @property
    def trainable(self) -> bool:
        """Whether ``gift train --model NAME`` trains this descriptor's own weights."""
        return self.architecture is not None and self.weights == self.name

    def weights_entries(self) -> tuple[str, ...]:
        """The manifest entries a descriptor loads: its model's, and XFeat's where it
        runs on XFeat's pretrained network."""
        if self.family == XFEAT_PEER:
            return (XFEAT,)
        if self.architecture is None:
            return ()
        own = (self.weights,) if self.weights else ()  # None: nothing trained here
        backbone = (XFEAT,) if self.architecture.pretrained_backbone else ()
        return (*own, *backbone)


_GIFT = ModelSettings(GROUP_KIND, (16, 32, 32, 32), (1,), GIFT_GRID)
_GIFT_DW = ModelSettings(
    GROUP_KIND,
    (16, 32, 32, 32),
    (1,),
    replace(GIFT_GRID, scale_step=0.7071),
    window=GroupWindow("detector", depth=11, reference_size=2.0, interpolate=True),
)
_GIFT_XF = ModelSettings(
    GROUP_KIND,
    (),
    (),
    replace(GIFT_GRID, scale_step=0.7071),
    window=GroupWindow("detector", depth=11, reference_size=3.0, interpolate=True),
    backbone=XFEAT,
    centre_share=0.9,
    patch=PatchReading(size=64, extent=8.0, share=0.6),
)
_GIFT_XF_FAST = ModelSettings(
    GROUP_KIND,
    (),
    (),
    GroupGrid(1, 0.7071, (-90.0, 0.0, 90.0)),
    window=GroupWindow("detector", depth=11, reference_size=3.0, interpolate=True),
    backbone=XFEAT,
    centre_share=1.0,
    patch=PatchReading(size=64, extent=8.0, share=0.6),
    centre_references=(3.0, 6.0),
)
_GIFT_XF_LITE = replace(
    _GIFT_XF_FAST,
    window=replace(_GIFT_XF_FAST.window, level_stride=2),
    patch=PatchReading(size=32, extent=8.0, share=0.2, blocks=XFEAT_BLOCKS),
)
_GIFT_XF_S = replace(
    _GIFT_XF,
    window=replace(_GIFT_XF.window, mode="scale"),
    patch=replace(_GIFT_XF.patch, share=0.2, blocks=("block_fusion",)),
    image_share=0.3,
)


def _learned(name: str, summary: str, architecture: ModelSettings, mp: float, kp: float, **kw):
    return DescriptorSpec(name, summary, LEARNED, mp, kp, architecture, name, **kw)


_SPECS = (
    _learned(
        GROUP_KIND,  # the paper's model is named as its kind
        "the paper's GIFT: group CNNs over 5 scales x 5 rotations (-90..90 deg)",
        _GIFT,
        1.8e9,
        3000,
        compare=True,
    ),
    _learned(
        "gift-dw",
        "GIFT, its windows at each keypoint's detected scale and orientation",
        _GIFT_DW,
        3.1e9,
        3000,
    ),
    DescriptorSpec(
        "gift-s",
        "gift-dw's weights read upright (the scale window alone)",
        LEARNED,
        1.8e9,
        3000,
        _GIFT_DW,
        "gift-dw",
        window_mode="scale",
    ),
    _learned(
        "gift-xf",
        "gift-xf-fast's parent: 8 turns and group CNNs, twice the time",
        _GIFT_XF,
        1.3e9,
        3000,
    ),
    _learned(
        "gift-xf-lite",
        "the default: XFeat distilled for turned 32 px keypoint patches, 4 quarter-turn warps",
        _GIFT_XF_LITE,
        0.5e9,
        3000,
        compare=True,
    ),
    DescriptorSpec(
        "gift-xf-fast",
        "gift-xf-lite's teacher: 64 px patches read by the published XFeat",
        LEARNED,
        0.5e9,
        3000,
        _GIFT_XF_FAST,
    ),
    _learned(
        "gift-xf-s",
        "gift-xf upright, with XFeat's own feature: upright photos only",
        _GIFT_XF_S,
        1.0e9,
        3000,
    ),
    _learned(
        "gift-r",
        "the paper's GIFT-R: 5 scales x 8 rotations over the full circle",
        ModelSettings(GROUP_KIND, (16, 32, 32, 32), (1,), GIFT_R_GRID),
        3.2e9,
        3000,
    ),
    _learned(
        PLAIN_KIND,  # as its kind
        "the paper's vanilla-CNN baseline (no groups)",
        ModelSettings(PLAIN_KIND, (32, 64, 128, 128), (0, 1, 2)),
        0.5e9,
        500,
    ),
    DescriptorSpec(
        XFEAT,
        "XFeat's published descriptors (CVPR 2024), upright",
        XFEAT_PEER,
        0.25e9,
        500,
        compare=True,
    ),
    DescriptorSpec(
        SIFT_PEER,
        "OpenCV's SIFT, at the keypoints' DoG scale and orientation",
        SIFT_PEER,
        0.25e9,
        2000,
        compare=True,
    ),
)

REGISTRY: dict[str, DescriptorSpec] = {spec.name: spec for spec in _SPECS}
"""Every descriptor by name, in table order."""

DESCRIPTORS = tuple(REGISTRY)
"""The descriptor names (``--descriptor``), in table order."""

DEFAULT_DESCRIPTOR = "gift-xf-lite"
"""The descriptor of ``gift extract``'s default settings: the winner on real photographs,
upright and rolled (docs/model.md, "Which descriptor")."""

PAPER_DESCRIPTOR = GROUP_KIND
"""The paper's GIFT, the model ``gift train`` trains unless told otherwise."""


COMPARED = tuple(name for name, spec in REGISTRY.items() if spec.compare)
"""The descriptors ``gift bench`` compares unless told otherwise."""

TRAINABLE = tuple(name for name, spec in REGISTRY.items() if spec.trainable)
"""The models ``gift train --model`` trains: the learned descriptors with weights of
their own (a reading, ``gift-s``, uses another's)."""


def descriptor_spec(name: str) -> DescriptorSpec:
    """The spec of a descriptor name.

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    if name not in REGISTRY:
        raise ValueError(f"unknown descriptor {name!r}; choose from {list(DESCRIPTORS)}")
    return REGISTRY[name]


def architecture(name: str) -> ModelSettings:
    """The architecture of a learned descriptor.

    Raises:
        ValueError: an unknown name, or one that is not a learned model.
    """
    spec = descriptor_spec(name)
    if spec.architecture is None:
        raise ValueError(f"{name!r} is not a learned model; choose from {list(TRAINABLE)}")
    return spec.architecture
