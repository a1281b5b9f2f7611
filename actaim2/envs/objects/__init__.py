"""Articulated objects: procedural instances of the six categories and a PartNet-Mobility loader.

Examples:
    >>> from actaim2.envs.objects import procedural_object, list_procedural
    >>> len(list_procedural())
    48
    >>> asset = procedural_object("door", 0)  # doctest: +SKIP
"""

from __future__ import annotations

import os

from .loader import (
    TYPICAL_SIZE,
    ArticulatedObjectAsset,
    JointInfo,
    ObjectAssetError,
    load_partnet_mobility,
)
from .procedural import (
    CATEGORIES,
    GENERATOR_VERSION,
    INSTANCES_PER_CATEGORY,
    default_cache_dir,
    generate,
    write_design,
)

__all__ = [
    "CATEGORIES",
    "GENERATOR_VERSION",
    "INSTANCES_PER_CATEGORY",
    "TYPICAL_SIZE",
    "ArticulatedObjectAsset",
    "JointInfo",
    "ObjectAssetError",
    "default_cache_dir",
    "generate",
    "list_procedural",
    "load_partnet_mobility",
    "procedural_object",
    "resolve_object",
    "write_design",
]


def procedural_object(category: str, index: int, *, cache_dir: str | os.PathLike | None = None
                      ) -> ArticulatedObjectAsset:
    """Generate (or reuse from the cache) instance ``index`` of ``category`` and load it.

    The instance is written in the PartNet-Mobility format and read back by
    :func:`load_partnet_mobility`, the same loader that serves the real dataset.
    """
    return load_partnet_mobility(write_design(generate(category, index), cache_dir))


def list_procedural(categories=None, *, instances: int = INSTANCES_PER_CATEGORY) -> list[tuple[str, int]]:
    """``(category, index)`` of every procedural instance, category by category."""
    cats = list(CATEGORIES) if categories is None else list(categories)
    for c in cats:
        if c not in CATEGORIES:
            raise ValueError(f"unknown category {c!r}; expected one of {sorted(CATEGORIES)}")
    return [(c, i) for c in cats for i in range(instances)]


def resolve_object(spec: str | os.PathLike | ArticulatedObjectAsset, *,
                   cache_dir: str | os.PathLike | None = None) -> ArticulatedObjectAsset:
    """Turn an object spec into an asset.

    ``spec`` is an asset, a PartNet-Mobility folder, or ``"category:index"`` /
    ``"category_index"`` for a procedural instance (``"storage_furniture:3"``).
    """
    if isinstance(spec, ArticulatedObjectAsset):
        return spec
    text = str(spec)
    if os.path.isdir(text):
        return load_partnet_mobility(text)
    for sep in (":", "_"):
        head, _, tail = text.rpartition(sep)
        if head in CATEGORIES and tail.isdigit():
            return procedural_object(head, int(tail), cache_dir=cache_dir)
    raise ValueError(f"cannot resolve object {text!r}: expected a PartNet-Mobility folder or "
                     f"'category:index' with category in {sorted(CATEGORIES)}")
