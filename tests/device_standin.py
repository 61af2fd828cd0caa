"""A stand-in accelerator for CPU-only test machines: tensors that say they live on another device
(``meta``) but hold real CPU data, and a checker that fails on every device mix a GPU would refuse.

Why. A CPU build cannot make CUDA tensors. The real ``meta`` device has no data, so ``.item()``, marching
cubes and every numpy hand-off fail long before a training step ends; ``FakeTensorMode`` has the same
limit and cannot build modules on fake CUDA. Neither sees a CPU ``torch.Generator`` passed to
``torch.rand(..., device=other)``. Here every op really runs on the CPU, so whole training steps,
reconstructions and evaluations run, while:

* :class:`StandinTensor` reports ``device == STANDIN`` (``meta``) and wraps a CPU tensor;
* :class:`DeviceCheck` (a ``TorchDispatchMode``) unwraps every op's arguments, raises
  :class:`DeviceMismatch` when a stand-in tensor meets a CPU tensor of one or more dimensions (0-dim
  CPU tensors pass, as CUDA allows them, and so do CPU index tensors of ``x[idx]``), or when a real
  ``meta`` tensor appears (data lost), runs the op on the CPU and wraps its outputs again. ``copy_``
  and ``to`` may cross devices, as on a GPU;
* :class:`GeneratorCheck` (a ``TorchFunctionMode``) raises when an op's ``generator=`` is on another
  device than the op, and makes ``torch.tensor``/``as_tensor``/``asarray``/``new_tensor`` asked for
  the stand-in device on the CPU, then wraps them (they would make data-less meta tensors);
* ``torch.Generator(device=STANDIN)`` gives a CPU generator of the subclass :class:`StandinGenerator`
  (the checker reads its device as the stand-in's).

Use :func:`standin_device` as a context manager; it yields the device to pass as ``device=``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

STANDIN = torch.device("meta")
_RealGenerator = torch.Generator
_CROSSING = {torch.ops.aten._to_copy.default, torch.ops.aten.copy_.default, torch.ops.aten._local_scalar_dense.default}

_CPU_INDICES = {torch.ops.aten.index.Tensor, torch.ops.aten.index_put_.default, torch.ops.aten.index_put.default,
                torch.ops.aten._index_put_impl_.default}
_FROM_DATA = {torch.tensor, torch.as_tensor, torch.asarray, torch.Tensor.new_tensor}


class DeviceMismatch(RuntimeError):
    """An op mixed devices (or a generator's device with the op's), as a GPU run would refuse."""


class StandinGenerator(_RealGenerator):
    """A CPU generator that the checker treats as one on the stand-in device."""


class _GeneratorFactory(_RealGenerator):
    """What ``torch.Generator`` is inside :func:`standin_device`."""

    def __new__(cls, device: str | torch.device = "cpu"):
        if torch.device(device).type == STANDIN.type:
            return StandinGenerator()
        return _RealGenerator(device)


class StandinTensor(torch.Tensor):
    """A CPU tensor (``elem``) that reports the stand-in device."""

    elem: torch.Tensor

    @staticmethod
    def __new__(cls, elem: torch.Tensor) -> StandinTensor:
        out = torch.Tensor._make_wrapper_subclass(cls, elem.shape, strides=elem.stride(),
                                                  storage_offset=elem.storage_offset(), dtype=elem.dtype,
                                                  layout=elem.layout, device=STANDIN,
                                                  requires_grad=elem.requires_grad)
        out.elem = elem
        return out

    def __repr__(self) -> str:
        return f"StandinTensor({self.elem!r})"

    @property
    def is_meta(self) -> bool:
        """False: it holds data (torch skips ``load_state_dict`` into meta parameters, for one)."""
        return False

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        raise DeviceMismatch(f"{func} on a stand-in tensor outside standin_device()")


def _leaves(x):
    """The leaves of an op's arguments (tuples, lists and dicts of them): torch's pytree is 4x slower here."""
    if isinstance(x, (tuple, list)):
        for v in x:
            yield from _leaves(v)
    elif isinstance(x, dict):
        for v in x.values():
            yield from _leaves(v)
    else:
        yield x


def _map(fn, x):
    if isinstance(x, tuple):
        return tuple(_map(fn, v) for v in x)
    if isinstance(x, list):
        return [_map(fn, v) for v in x]
    if isinstance(x, dict):
        return {k: _map(fn, v) for k, v in x.items()}
    return fn(x)


def _device_type(device) -> str:
    return torch.device(device).type if not isinstance(device, int) else "cuda"


class DeviceCheck(TorchDispatchMode):
    """Runs every op on the CPU; raises :class:`DeviceMismatch` on a mix (module docstring)."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        seen = set()
        checked = (args[0], *args[2:]) if func in _CPU_INDICES else (args, kwargs)  # CUDA takes CPU indices
        for t in _leaves(checked):
            if isinstance(t, StandinTensor):
                seen.add(STANDIN.type)
            elif isinstance(t, torch.Tensor):
                if t.device.type == STANDIN.type:
                    raise DeviceMismatch(f"{func}: a real meta tensor (made outside the checker's reach; no data)")
                if t.dim() > 0:
                    seen.add(t.device.type)
        target = kwargs.get("device")
        op_device = _device_type(target) if target is not None else (STANDIN.type if STANDIN.type in seen else "cpu")
        if len(seen) > 1 and func not in _CROSSING:
            raise DeviceMismatch(f"{func}: tensors on {sorted(seen)} in one op")
        wrappers: dict[int, StandinTensor] = {}

        def unwrap(t):
            if isinstance(t, StandinTensor):
                wrappers[id(t.elem)] = t
                return t.elem
            return t

        args, kwargs = _map(unwrap, args), _map(unwrap, kwargs)
        if target is not None:
            kwargs["device"] = torch.device("cpu")
        out = func(*args, **kwargs)

        def wrap(t):
            if not isinstance(t, torch.Tensor):
                return t
            if id(t) in wrappers:  # an in-place op or out=: the same tensor the caller holds
                return wrappers[id(t)]
            return StandinTensor(t) if op_device == STANDIN.type else t

        return _map(wrap, out)


class GeneratorCheck(TorchFunctionMode):
    """Generators must be on the op's device; explicit stand-in factories run on the CPU and are wrapped."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        device = kwargs.get("device")
        generator = kwargs.get("generator")
        if generator is not None:
            op_device = _device_type(device) if device is not None else next(
                (t.device.type for t in _leaves((args, kwargs)) if isinstance(t, torch.Tensor)), "cpu")
            gen_device = STANDIN.type if isinstance(generator, StandinGenerator) else generator.device.type
            if gen_device != op_device:
                raise DeviceMismatch(f"{getattr(func, '__name__', func)}: generator on {gen_device}, op on {op_device}")
        if func is torch.Tensor.new_tensor and device is None and isinstance(args[0], StandinTensor):
            device = STANDIN
        if device is not None and _device_type(device) == STANDIN.type and func in _FROM_DATA:
            # These make a real (empty) meta tensor without an op the dispatch mode could run: build on the CPU.
            out = func(*args, **{**kwargs, "device": torch.device("cpu")})
            return _map(lambda t: StandinTensor(t) if isinstance(t, torch.Tensor)
                        and not isinstance(t, StandinTensor) else t, out)
        return func(*args, **kwargs)


@contextlib.contextmanager
def standin_device() -> Iterator[torch.device]:
    """Run the body with the stand-in device checked; yields the device to pass as ``device=``."""
    import torch._dynamo  # noqa: F401  (imported before torch.Generator is swapped: its annotations use it)

    torch.Generator = _GeneratorFactory
    try:
        with GeneratorCheck(), DeviceCheck():
            yield STANDIN
    finally:
        torch.Generator = _RealGenerator
