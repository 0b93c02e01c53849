"""Which of two sets of nested settings (dicts, as JSON stores them) differ, for messages
that name the changed fields."""

from __future__ import annotations


def flatten_settings(settings: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in settings.items():
        if isinstance(v, dict):
            out.update(flatten_settings(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_settings(old: dict, new: dict) -> list[tuple[str, object, object]]:
    """``(dotted key, old value, new value)`` of every setting that differs, by key (a
    missing one is None)."""
    a, b = flatten_settings(old), flatten_settings(new)
    return [(k, a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)]
