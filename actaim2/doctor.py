"""``actaim2 doctor``: what this installation can do."""

from __future__ import annotations

import importlib
import importlib.metadata
import platform
import re
from typing import Any

from .modules.contact_graspnet import find_contact_graspnet_checkpoint
from .modules.encoders import active_encoder_description
from .weights import find_vgg19_weights

PACKAGES = ["torch", "torchrl", "tensordict", "mani-skill", "sapien", "open3d", "numpy", "scikit-learn"]


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def render_device() -> tuple[dict | None, str | None]:
    """The Vulkan device SAPIEN renders with: ``({"name", "kind"}, None)`` or ``(None, reason)``."""
    try:
        import sapien

        sapien.render.RenderSystem()
        summary = sapien.render.get_device_summary()
    except Exception as e:  # SAPIEN raises RuntimeError when no device is found
        return None, f"SAPIEN found no rendering device: {e}"
    name = None
    for block in summary.split("GPU:")[1:]:
        first = block.strip().splitlines()[0].strip()
        if re.search(r"Supported:\s*1", block):
            name = first
            break
    if name is None:
        return None, f"SAPIEN lists no supported rendering device:\n{summary}"
    cpu = bool(re.search(r"llvmpipe|lavapipe|swiftshader", name, re.I))
    return {"name": name, "kind": "cpu" if cpu else "gpu"}, None


def sim_backends() -> dict[str, Any]:
    out: dict[str, Any] = {}
    try:
        import sapien

        sapien.Scene()
        out["physx_cpu"] = True
    except Exception as e:
        out["physx_cpu"] = f"unavailable: {e}"
    try:
        import torch

        out["physx_cuda"] = bool(torch.cuda.is_available())
    except Exception as e:  # pragma: no cover
        out["physx_cuda"] = f"unavailable: {e}"
    return out


def available_weights() -> dict[str, str | None]:
    """Which pretrained weights exist locally: ``{name: path or None}``."""
    vgg, cgn = find_vgg19_weights(), find_contact_graspnet_checkpoint()
    return {"vgg19_imagenet": str(vgg) if vgg else None, "contact_graspnet": str(cgn) if cgn else None}


def report() -> dict[str, Any]:
    """Everything ``actaim2 doctor --json`` prints."""
    device, reason = render_device()
    rep: dict[str, Any] = {
        "python": platform.python_version(),
        "versions": {p: _version(p) for p in PACKAGES},
        "render_device": device,
        "sim_backends": sim_backends(),
        "weights": available_weights(),
    }
    try:
        importlib.import_module("open3d")
        rep["open3d_import"] = True
    except Exception as e:
        rep["open3d_import"] = f"failed: {e} (open3d needs the system library libusb-1.0-0)"
    rep["image_encoder"] = active_encoder_description()
    problems = []
    if device is None:
        problems.append(reason)
    if rep["open3d_import"] is not True:
        problems.append(rep["open3d_import"])
    rep["ok"] = not problems
    rep["problems"] = problems
    return rep
