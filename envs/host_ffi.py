"""A Python function as an XLA:CPU FFI target (through ctypes): one float32 buffer in, one out.

Why not `jax.pure_callback`: it hands its callback JAX arrays, and the `device_put` that
makes them costs ~310 of the ~365 µs a trivial callback takes on a 2-core CPU (jaxlib
0.10). An FFI target gets XLA's own buffers: the function reads the input and writes the
output in place, for ~35 µs a call. XLA's FFI C API is versioned and stable across
releases; only the structs below (from `xla/ffi/api/c_api.h`) are used.

Targets are registered for XLA:CPU only: a program on an accelerator needs `pure_callback`.
The function must be pure (XLA may drop or merge calls like any op) and thread-safe (XLA
may run independent calls at once). A Python exception inside it fails the computation
with its message.
"""

from __future__ import annotations

import ctypes
import itertools
import traceback
import warnings
from collections.abc import Callable

import jax
import numpy as np

__all__ = ["available", "register", "call"]

_F32 = 11  # XLA_FFI_DataType_F32
_EXECUTE = 3  # XLA_FFI_ExecutionStage_EXECUTE
_METADATA = 1  # XLA_FFI_Extension_Metadata
_UNKNOWN = 2  # XLA_FFI_Error_Code_UNKNOWN


class _ExtensionBase(ctypes.Structure):
    pass


_ExtensionBase._fields_ = [("struct_size", ctypes.c_size_t), ("type", ctypes.c_int),
                           ("next", ctypes.POINTER(_ExtensionBase))]


class _Buffer(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p), ("dtype", ctypes.c_int),
                ("data", ctypes.c_void_p), ("rank", ctypes.c_int64), ("dims", ctypes.POINTER(ctypes.c_int64))]


class _List(ctypes.Structure):  # XLA_FFI_Args and XLA_FFI_Rets have this one layout
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p), ("size", ctypes.c_int64),
                ("types", ctypes.POINTER(ctypes.c_int)), ("items", ctypes.POINTER(ctypes.c_void_p))]


class _Attrs(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p), ("size", ctypes.c_int64),
                ("types", ctypes.c_void_p), ("names", ctypes.c_void_p), ("attrs", ctypes.c_void_p)]


class _ApiVersion(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("major_version", ctypes.c_int), ("minor_version", ctypes.c_int)]


class _Metadata(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("api_version", _ApiVersion), ("traits", ctypes.c_uint32)]


class _MetadataExtension(ctypes.Structure):
    _fields_ = [("extension_base", _ExtensionBase), ("metadata", ctypes.POINTER(_Metadata))]


class _ErrorCreateArgs(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("message", ctypes.c_char_p), ("errc", ctypes.c_int)]


_ErrorCreate = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_ErrorCreateArgs))


class _Api(ctypes.Structure):  # only as far as XLA_FFI_Error_Create, its first function
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api_version", _ApiVersion), ("internal_api", ctypes.c_void_p), ("error_create", _ErrorCreate)]


class _CallFrame(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.POINTER(_ExtensionBase)),
                ("api", ctypes.POINTER(_Api)), ("ctx", ctypes.c_void_p), ("stage", ctypes.c_int),
                ("args", _List), ("rets", _List), ("attrs", _Attrs), ("future", ctypes.c_void_p)]


_Handler = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_CallFrame))
_alive: list = []  # XLA keeps the function pointers for the life of the process
_names = itertools.count()


def _array(ptr: int) -> np.ndarray:
    """A float32 view of an XLA_FFI_Buffer's data."""
    buf = ctypes.cast(ptr, ctypes.POINTER(_Buffer)).contents
    if buf.dtype != _F32:
        raise TypeError(f"host_ffi: float32 buffers only, got XLA dtype {buf.dtype}")
    shape = tuple(buf.dims[i] for i in range(buf.rank))
    n = int(np.prod(shape, dtype=np.int64))
    if n == 0:
        return np.empty(shape, np.float32)
    return np.frombuffer((ctypes.c_float * n).from_address(buf.data), np.float32).reshape(shape)


def _error(frame: _CallFrame, message: str) -> int:
    args = _ErrorCreateArgs(ctypes.sizeof(_ErrorCreateArgs), None, message.encode(), _UNKNOWN)
    return frame.api.contents.error_create(ctypes.byref(args))


def _handler(fn: Callable[[np.ndarray, np.ndarray], None]):
    def handle(frame_ptr):
        frame = frame_ptr.contents
        ext = frame.extension_start
        if ext and ext.contents.type == _METADATA:  # XLA asking which FFI version this handler speaks
            meta = ctypes.cast(ext, ctypes.POINTER(_MetadataExtension)).contents.metadata.contents
            meta.api_version.major_version, meta.api_version.minor_version = 0, 1
            meta.traits = 0
            return None
        if frame.stage != _EXECUTE:
            return None
        try:
            fn(_array(frame.args.items[0]), _array(frame.rets.items[0]))
        except BaseException:  # noqa: BLE001  (the computation fails with it, not the process)
            return _error(frame, traceback.format_exc())
        return None

    return _Handler(handle)


def register(fn: Callable[[np.ndarray, np.ndarray], None]) -> str:
    """Register `fn(inp, out)` (float32; `out` to be filled in place) as a new CPU FFI target;
    returns its name, for `call`."""
    name = f"msr_jax_host_{next(_names)}"
    handler = _handler(fn)
    _alive.append(handler)
    jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(handler), platform="cpu")
    return name


_works: list[bool] = []


def available() -> bool:
    """Whether this jaxlib runs such targets: checked once per process, on a probe that must
    give back its input plus one (False, with a warning, where registering or running fails)."""
    if not _works:
        try:
            name = register(lambda inp, out: np.add(inp, 1.0, out=out))
            x = jax.device_put(np.zeros((2, 3), np.float32), jax.local_devices(backend="cpu")[0])
            got = np.asarray(jax.jit(lambda x: call(name, x, (2, 3)))(x))
            _works.append(bool((got == 1.0).all()))
        except Exception as err:  # noqa: BLE001  (any failure means: use jax.pure_callback instead)
            warnings.warn(f"host_ffi: this jaxlib does not run ctypes FFI targets ({err}); host physics falls "
                          "back to jax.pure_callback, ~0.3 ms slower per call", RuntimeWarning, stacklevel=2)
            _works.append(False)
    return _works[0]


def call(name: str, x: jax.Array, out_shape: tuple[int, ...]) -> jax.Array:
    """The target `name` on float32 `x`, giving float32 `out_shape`; under `vmap` one call
    with every batch axis in front (as `pure_callback`'s "broadcast_all")."""
    fn = jax.ffi.ffi_call(name, jax.ShapeDtypeStruct(out_shape, np.float32), vmap_method="broadcast_all")
    return fn(x.astype(np.float32))
