"""The devices the learner runs on, and a fake accelerator that traces the CUDA path on a CPU-only build.

The learner reaches devices through the few functions here, so that a trace on the fake accelerator
runs the code a GPU runs, not a copy of it:

- ``available(device)``: whether torch can use ``device`` (CUDA: ``torch.cuda.is_available()``);
- ``generator(device, seed)``: the seeded ``torch.Generator`` of ``device``; ``generator_device`` the
  device its draws are made on;
- ``host(t)``: the designed device-to-host copies (the policy's hand-off to the actor, the block's
  metric read, the finite check, the reference mode's temperature solve), as numpy arrays.

**The fake accelerator** (``FAKE_ACCELERATOR = "fakecuda"``, inside ``fake_accelerator()``). A
CPU-only torch cannot give autograd a fake CUDA tensor: its CUDA device guard cannot be registered
from Python, and a backward through a fake ``device="cuda"`` parameter aborts the process (measured
with torch 2.13.0+cpu). So the trace runs on torch's PrivateUse1 backend, registered from Python as
"fakecuda", under ``FakeTensorMode``: tensors have shapes, dtypes and a device, and no data. Like
CUDA it is a device apart from the CPU: an op that meets a CPU tensor (other than a 0-dim one, as CUDA
allows) raises ``FakeTensorDeviceMismatchError``; an op whose result needs the data on the host
(``.item()``, ``.tolist()``, ``bool(t)``, ``nonzero``, boolean masks) raises
``DataDependentOutputException`` or ``DynamicOutputShapeException``; on CUDA each is a host sync.
``no_host_copies()`` also refuses device-to-host copies (``.cpu()``, ``.numpy()``, ``.to("cpu")``)
of its tensors, which fake tensors allow. Its stand-ins, each explicit: its generator is a CPU
generator standing for it (fake tensors draw nothing), and ``host`` of a fake tensor is ones of its
shape and dtype (there are no values to copy; ones keep the normaliser's divisions finite and every
member finite). Where code branches on the CUDA type itself (CUDA graphs, the sync debug mode, the
bf16 capability) only a real GPU can check it.
"""

from __future__ import annotations

import contextlib
import functools
import weakref
from collections.abc import Iterator

import numpy as np
import torch
from torch.overrides import TorchFunctionMode

from deep.config import FAKE_ACCELERATOR

_active: list[object] = []  # the FakeTensorMode of the open fake_accelerator() context, if any
_stand_ins: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # CPU generator -> the device it stands for


def available(device: torch.device | str) -> bool:
    """Whether torch can run on ``device``: the CPU always, CUDA where torch sees a device, the fake
    accelerator inside ``fake_accelerator()`` (outside it torch does not know the name)."""
    kind = device.split(":")[0] if isinstance(device, str) else device.type
    if kind == FAKE_ACCELERATOR:
        return bool(_active)
    if kind == "cuda":
        return torch.cuda.is_available()
    return kind == "cpu"


def generator(device: torch.device | str, seed: int) -> torch.Generator:
    """``torch.Generator(device).manual_seed(seed)``; for the fake accelerator a seeded CPU generator
    that stands for it (``generator_device`` gives the device it stands for)."""
    device = torch.device(device)
    if device.type == FAKE_ACCELERATOR:
        stand_in = torch.Generator().manual_seed(seed)
        _stand_ins[stand_in] = device
        return stand_in
    return torch.Generator(device).manual_seed(seed)


def generator_device(gen: torch.Generator) -> torch.device:
    """The device ``gen``'s draws are made on."""
    return _stand_ins.get(gen, gen.device)


def to_device(module: torch.nn.Module, device: torch.device | str) -> torch.nn.Module:
    """``module.to(device)``. Inside ``fake_accelerator()``, each parameter and buffer is replaced by
    its copy on the device instead (``Module.to`` swaps a fake tensor's contents in place, which the
    fake mode's own references to it forbid)."""
    device = torch.device(device)
    if not _active:
        return module.to(device)
    for sub in module.modules():
        for name, p in list(sub._parameters.items()):
            if p is not None:
                sub._parameters[name] = torch.nn.Parameter(p.detach().to(device), requires_grad=p.requires_grad)
        for name, b in list(sub._buffers.items()):
            if b is not None:
                sub._buffers[name] = b.to(device)
    return module


def host(t: torch.Tensor) -> np.ndarray:
    """A host (numpy) copy of ``t``: one device-to-host copy, a sync on CUDA. For a fake tensor,
    ones of its shape and dtype (the fake accelerator's stand-in: it has no values)."""
    t = t.detach()
    if _guards and t.device.type != "cpu":
        _guards[-1].count_host_copy(t)
    if _active and isinstance(t, torch._subclasses.fake_tensor.FakeTensor):
        if t.dtype not in _NUMPY_DTYPES:
            raise TypeError(f"host: no numpy dtype for {t.dtype} (convert it first, as .numpy() needs)")
        return np.ones(tuple(t.shape), dtype=_NUMPY_DTYPES[t.dtype])
    return t.cpu().numpy()


_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64, torch.float16: np.float16,
                 torch.int64: np.int64, torch.int32: np.int32, torch.uint8: np.uint8, torch.bool: np.bool_}  # fmt: skip


@contextlib.contextmanager
def on_host() -> Iterator[None]:
    """Host-side torch work (the actor's noise from its CPU generators) with real tensors, also inside
    ``fake_accelerator()``, whose fake mode it leaves for the duration."""
    if not _active:
        yield
        return
    from torch._subclasses.fake_tensor import unset_fake_temporarily

    with unset_fake_temporarily():
        yield


def _register() -> None:
    """Register the fake accelerator with torch, once per process (a PrivateUse1 backend can be named
    only once)."""
    name = torch._C._get_privateuse1_backend_name()
    if name == FAKE_ACCELERATOR:
        return
    if name != "privateuseone":
        raise RuntimeError(f"torch's PrivateUse1 backend is already registered as {name!r}: no fake accelerator")
    from torch.utils import backend_registration

    # Registered as not available, so that FakeTensorMode creates every tensor fake (it materialises
    # torch.tensor(...) on an available backend), while the backend's Python device guard lets autograd
    # record fakecuda tensors.
    class Hooks(backend_registration._DummyPrivateUse1Hook):
        def is_available(self) -> bool:
            return False

    class Module(backend_registration._DummyBackendModule):
        def is_available(self) -> bool:
            return False

    backend_registration._setup_privateuseone_for_python_backend(FAKE_ACCELERATOR, Module(), Hooks())


@functools.cache
def _fake_mode():
    """The process's FakeTensorMode (one for every ``fake_accelerator()`` context)."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    return FakeTensorMode(allow_non_fake_inputs=True)


@contextlib.contextmanager
def fake_accelerator() -> Iterator[torch.device]:
    """Inside: tensors are fake (no data), the "fakecuda" device exists, and ``available`` says so.
    Yields the device."""
    _register()
    mode = _fake_mode()
    _active.append(mode)
    try:
        with mode:
            yield torch.device(FAKE_ACCELERATOR, 0)
    finally:
        _active.pop()


class HostCopy(RuntimeError):
    """A device-to-host copy where none is allowed (inside one update)."""


_guards: list[no_host_copies] = []


class no_host_copies(TorchFunctionMode):  # lower case: a context manager, as torch's own modes
    """Inside: copying an accelerator tensor to the host (``.cpu()``, ``.numpy()``, ``.to`` or
    ``.copy_`` onto the CPU, ``.item()``, ``.tolist()``) raises HostCopy naming the op, the fake
    trace's stand-in for ``torch.cuda.set_sync_debug_mode("error")``. ``designed``: how many of the
    designed copies (``host``) are expected inside; one more raises HostCopy too."""

    COPIES = {torch.Tensor.cpu, torch.Tensor.numpy, torch.Tensor.item, torch.Tensor.tolist}

    def __init__(self, designed: int = 0) -> None:
        super().__init__()
        self.designed, self.host_copies = designed, 0

    def __enter__(self):
        _guards.append(self)
        return super().__enter__()

    def __exit__(self, *exc):
        _guards.remove(self)
        return super().__exit__(*exc)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        tensor = args[0] if args and isinstance(args[0], torch.Tensor) else None
        if tensor is not None and tensor.device.type != "cpu":
            if func in self.COPIES or (func is torch.Tensor.to and _to_cpu(args[1:], kwargs)):
                raise HostCopy(f"{_name(func)} of a {tensor.device.type} tensor {tuple(tensor.shape)} inside an update "
                               "(a host sync on CUDA)")  # fmt: skip
        if func is torch.Tensor.copy_ and args[0].device.type == "cpu" and args[1].device.type != "cpu":
            raise HostCopy(f"Tensor.copy_ from a {args[1].device.type} tensor into a CPU tensor inside an update "
                           "(a host sync on CUDA)")  # fmt: skip
        return func(*args, **kwargs)

    def count_host_copy(self, t: torch.Tensor) -> None:
        self.host_copies += 1
        if self.host_copies > self.designed:
            raise HostCopy(f"host() of a {t.device.type} tensor {tuple(t.shape)}: host copy {self.host_copies} inside "
                           f"an update, {self.designed} designed (a host sync on CUDA)")  # fmt: skip


def _to_cpu(args: tuple, kwargs: dict) -> bool:
    target = kwargs.get("device", args[0] if args else None)
    if isinstance(target, torch.Tensor):
        target = target.device
    if isinstance(target, (str, torch.device)):
        try:
            return torch.device(target).type == "cpu"
        except RuntimeError:  # a dtype given as a string is not a device
            return False
    return False


def _name(func) -> str:
    return f"Tensor.{func.__name__}" if hasattr(torch.Tensor, func.__name__) else func.__name__
