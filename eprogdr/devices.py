"""The torch device of a ``--device`` argument, checked against the devices this machine has.

``torch.device("cuda")`` is accepted on a machine without a GPU and fails at the first tensor moved to
it (``RuntimeError: ... no GPUs``); ``"meta"`` holds no data, so every result would be garbage or an
error deep in a forward. :func:`resolve_device` refuses both, and any name torch does not know, in one
line that lists the devices there are.
"""

from __future__ import annotations

import torch

from eprogdr.errors import InputError

FIELD = "--device"


def available_devices() -> list[str]:
    """The devices a tensor can be put on here: ``cpu``, then ``cuda:0`` ... and ``mps`` when present."""
    out = ["cpu"]
    if torch.cuda.is_available():
        out += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        out.append("mps")
    return out


def resolve_device(text: str | torch.device | None) -> torch.device:
    """``text`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``, a ``torch.device``) as a device of this
    machine; None: the first CUDA GPU when there is one, else the CPU.

    Raises InputError(field="--device") for a name torch does not know, a ``meta`` device, or a GPU
    this machine does not have, listing the available devices.
    """
    if text is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    have = ", ".join(available_devices())
    if isinstance(text, torch.device):
        device = text
    else:
        if not isinstance(text, str) or not text.strip():
            raise InputError(f"expected a device name, got {text!r} (this machine has: {have})", field=FIELD)
        try:
            device = torch.device(text.strip())
        except (RuntimeError, ValueError):
            raise InputError(f"unknown device {text!r} (this machine has: {have})", field=FIELD) from None
    if device.type == "cpu":
        return device
    if device.type == "meta":
        raise InputError(
            f"{str(device)!r} holds no data and cannot run a network (this machine has: {have})", field=FIELD
        )
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise InputError(f"{str(device)!r}: this machine has no CUDA GPU (it has: {have})", field=FIELD)
        if device.index is not None and device.index >= count:
            raise InputError(
                f"{str(device)!r}: this machine has {count} CUDA GPU(s) (it has: {have})", field=FIELD
            )
        return device
    if device.type == "mps":
        if "mps" not in available_devices():
            raise InputError(f"'mps': this machine has no Apple GPU (it has: {have})", field=FIELD)
        return device
    raise InputError(f"{str(device)!r}: not a device this machine has (it has: {have})", field=FIELD)


__all__ = ["available_devices", "resolve_device"]
