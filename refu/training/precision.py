"""Mixed precision and TF32 for the trainers on CUDA (an option; off on the CPU).

``--amp bf16`` runs the forward passes under ``torch.autocast`` in bfloat16 (Ampere and later: H100,
A100; same exponent range as float32, so no loss scaling), ``--amp fp16`` in float16 with a
``GradScaler`` (dynamic loss scaling: the loss is multiplied before backward, gradients are unscaled
before the optimiser step, and a step whose gradients overflow is skipped while the scale halves).
Autocast keeps the numerically delicate ops in float32 (``exp``, ``log``, ``cumprod``, ``softplus``,
losses), so the volume renderer's transmittance and the GAN losses stay in float32; the R1 penalty of the
refinement stage (a gradient of a gradient) is computed outside autocast. ``--tf32`` lets float32
matmuls and convolutions use TF32 tensor cores (``torch.backends.cuda.matmul.allow_tf32``,
``torch.backends.cudnn.allow_tf32``): about 10 mantissa bits instead of 23, several times faster.

On the CPU both are refused with a note (CPU autocast is slower than float32 for these networks, and
TF32 does not exist there). Under ``torchrun`` every rank holds its own scaler; gradients are averaged
before the scaler looks at them, so every rank skips the same steps and the weights stay in sync.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Literal

import torch

AmpChoice = Literal["off", "bf16", "fp16"]
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


@dataclass(frozen=True)
class PrecisionConfig:
    """What the user asked for (``--amp``, ``--tf32``)."""

    amp: AmpChoice = "off"
    """Autocast dtype of the forward passes: off, bfloat16, or float16 with loss scaling."""
    tf32: bool = False
    """TF32 tensor cores for float32 matmuls and convolutions."""

    def __post_init__(self) -> None:
        if self.amp not in ("off", "bf16", "fp16"):
            raise ValueError(f"amp must be 'off', 'bf16' or 'fp16', got {self.amp!r}")


class MixedPrecision:
    """Autocast context and loss scaling for one trainer (a no-op when ``dtype`` is None)."""

    def __init__(self, *, device_type: str, dtype: torch.dtype | None, notes: tuple[str, ...] = ()) -> None:
        self.device_type = device_type
        self.dtype = dtype
        self.notes = notes
        self.scaler = torch.amp.GradScaler(device_type, enabled=dtype == torch.float16)

    @classmethod
    def for_device(cls, config: PrecisionConfig, device: torch.device | str) -> MixedPrecision:
        """``config`` on ``device``: honoured on CUDA (TF32 switched on process-wide here), refused with a
        note elsewhere."""
        device = torch.device(device)
        notes: list[str] = []
        if device.type != "cuda":
            for asked, name in ((config.amp != "off", f"--amp {config.amp}"), (config.tf32, "--tf32")):
                if asked:
                    notes.append(f"{name} ignored: mixed precision and TF32 are for CUDA devices, this run is on "
                                 f"{device.type}")
            return cls(device_type=device.type, dtype=None, notes=tuple(notes))
        torch.backends.cuda.matmul.allow_tf32 = config.tf32
        torch.backends.cudnn.allow_tf32 = config.tf32
        dtype = _DTYPES.get(config.amp)
        if dtype == torch.bfloat16 and not torch.cuda.is_bf16_supported():
            notes.append("--amp bf16: this GPU has no bfloat16; using fp16 with loss scaling")
            dtype = torch.float16
        return cls(device_type="cuda", dtype=dtype, notes=tuple(notes))

    @property
    def enabled(self) -> bool:
        return self.dtype is not None

    def describe(self) -> str:
        """One line for the log and the checkpoint info."""
        if self.dtype is None:
            return "float32"
        return f"autocast {str(self.dtype).removeprefix('torch.')}" + (" + loss scaling" if self.scaler.is_enabled()
                                                                        else "")

    def autocast(self):
        """Context of a forward pass."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def backward(self, loss: torch.Tensor) -> None:
        """``loss.backward()``, scaled when loss scaling is on."""
        self.scaler.scale(loss).backward()

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        """``optimizer.step()`` on unscaled gradients (skipped when they overflowed)."""
        if self.scaler.is_enabled():
            self.scaler.step(optimizer)
        else:
            optimizer.step()

    def update(self) -> None:
        """Adjust the loss scale once per iteration, after every optimiser of the iteration stepped."""
        if self.scaler.is_enabled():
            self.scaler.update()

    def state_dict(self) -> dict:
        return self.scaler.state_dict()
