"""Read PyTorch ``.pth`` checkpoints with the standard library and numpy only.

Both serialisations: **legacy** (torch < 1.6; the published Monodepth2/DNet weights: pickles and
raw storages in one stream) and **zip** (torch >= 1.6; torchvision's ImageNet weights). Tensors
come from ``torch._utils._rebuild_tensor_v2`` calls on persistent-id storages. Unpickling is
restricted to tensor rebuilds, storage types, ``collections.OrderedDict`` and plain values; any
other global raises :class:`UnsafeCheckpointError` before it is called. Public API:
:func:`load` (tensors as ``np.ndarray``) and :func:`load_state_dict` (a flat ``{str: array |
value}``). Formats byte by byte: docs/weights.md.
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["load", "load_state_dict", "CheckpointFormatError", "UnsafeCheckpointError"]

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL = 1001


class CheckpointFormatError(ValueError):
    """The file is not a readable torch checkpoint (truncated, corrupt, unknown layout)."""


class UnsafeCheckpointError(CheckpointFormatError):
    """The pickle names a global outside the tensor/storage/OrderedDict allow-list."""


# torch storage class name -> numpy dtype of one element (bfloat16 is widened on load).
_STORAGE_DTYPES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype("<u2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


class _StorageType:
    """Stand-in for ``torch.<Name>Storage``: carries only the element dtype."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]

    def __repr__(self) -> str:
        return f"torch.{self.name}"


class _Storage:
    """A storage named in the pickle; ``data`` (1-D numpy) is filled once the bytes are read."""

    def __init__(self, stype: _StorageType, key: str, numel: int):
        self.stype, self.key, self.numel = stype, key, int(numel)
        self.data: np.ndarray | None = None


class _StorageView:
    """Legacy view of a root storage: elements [offset, offset + numel)."""

    def __init__(self, root: _Storage, offset: int, numel: int):
        self.root, self.offset, self.numel = root, int(offset), int(numel)


class _PendingTensor:
    """``_rebuild_tensor_v2`` result before storages are read; resolved to ``np.ndarray``."""

    def __init__(self, storage, offset, size, stride):
        self.storage = storage
        self.offset = int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    """Replacement for torch._utils._rebuild_tensor[_v2]; extra args (requires_grad, hooks) unused."""
    return _PendingTensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, *_ignored):
    """Replacement for torch._utils._rebuild_parameter[_with_state]: a Parameter is its tensor."""
    return data


_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch", "Size"): tuple,
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals and records storage persistent ids."""

    def __init__(self, file, source: str, storages: dict[str, _Storage] | None):
        super().__init__(file, encoding="utf-8")
        self._source = source
        self._storages = storages

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED_GLOBALS:
            return _ALLOWED_GLOBALS[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise UnsafeCheckpointError(
            f"{self._source}: refusing to load global '{module}.{name}': only tensor rebuilds, "
            "torch storage types, collections.OrderedDict and plain values are allowed in a checkpoint"
        )

    def persistent_load(self, pid):
        if self._storages is None:
            raise CheckpointFormatError(
                f"{self._source}: unexpected persistent id {pid!r} in a header pickle"
            )
        if not (isinstance(pid, tuple) and len(pid) in (5, 6) and pid[0] == "storage"):
            raise CheckpointFormatError(f"{self._source}: unsupported persistent id {pid!r}")
        stype, key, _location, numel = pid[1], str(pid[2]), pid[3], pid[4]
        if not isinstance(stype, _StorageType):
            raise CheckpointFormatError(
                f"{self._source}: storage {key} has unsupported type {stype!r}"
            )
        storage = self._storages.setdefault(key, _Storage(stype, key, numel))
        view = pid[5] if len(pid) == 6 else None
        if view is not None:  # legacy view: (view_key, offset, view_numel)
            return _StorageView(storage, view[1], view[2])
        return storage


def _unpickle(data: bytes | io.BufferedIOBase, source: str, storages=None):
    stream = io.BytesIO(data) if isinstance(data, (bytes, bytearray)) else data
    try:
        return _RestrictedUnpickler(stream, source, storages).load()
    except CheckpointFormatError:
        raise
    except Exception as exc:  # EOFError, UnpicklingError, struct errors on a damaged stream
        raise CheckpointFormatError(
            f"{source}: cannot unpickle ({type(exc).__name__}: {exc}); "
            "the file is truncated or not a torch checkpoint"
        ) from exc


def _storage_array(raw: bytes, storage: _Storage, little_endian: bool, source: str) -> np.ndarray:
    dtype = storage.stype.dtype
    need = storage.numel * dtype.itemsize
    if len(raw) < need:
        raise CheckpointFormatError(
            f"{source}: storage {storage.key} holds {len(raw)} bytes, expected {need} "
            f"({storage.numel} x {storage.stype.name}); the file is truncated"
        )
    arr = np.frombuffer(raw, dtype=dtype, count=storage.numel)
    if not little_endian and dtype.itemsize > 1:
        arr = arr.byteswap()
    if storage.stype.name == "BFloat16Storage":
        arr = (arr.astype(np.uint32) << 16).view(np.float32)
    return arr


def _resolve(obj, source: str):
    """Replace every _PendingTensor in a nested container by a numpy array (copied, owned)."""
    if isinstance(obj, _PendingTensor):
        st = obj.storage
        base, start = (st.root, st.offset) if isinstance(st, _StorageView) else (st, 0)
        if base.data is None:
            raise CheckpointFormatError(f"{source}: storage {base.key} was never written")
        flat = base.data
        last = start + obj.offset + sum((n - 1) * s for n, s in zip(obj.size, obj.stride) if n > 0)
        if any(n == 0 for n in obj.size):
            return np.zeros(obj.size, flat.dtype)
        if obj.offset < 0 or any(s < 0 for s in obj.stride) or last >= flat.size:
            raise CheckpointFormatError(
                f"{source}: tensor view (offset {obj.offset}, size {obj.size}, "
                f"stride {obj.stride}) exceeds storage {base.key} of {flat.size}"
            )
        view = np.lib.stride_tricks.as_strided(
            flat[start + obj.offset :],
            shape=obj.size,
            strides=tuple(s * flat.itemsize for s in obj.stride),
            writeable=False,
        )
        return np.array(view)
    if isinstance(obj, collections.OrderedDict):
        return collections.OrderedDict((k, _resolve(v, source)) for k, v in obj.items())
    if isinstance(obj, dict):
        return {k: _resolve(v, source) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve(v, source) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_resolve(v, source) for v in obj)
    return obj


def _load_legacy(f, source: str):
    magic = _unpickle(f, source)
    if magic != LEGACY_MAGIC:
        raise CheckpointFormatError(
            f"{source}: not a torch checkpoint (bad magic number {magic!r})"
        )
    protocol = _unpickle(f, source)
    if protocol != LEGACY_PROTOCOL:
        raise CheckpointFormatError(f"{source}: unsupported legacy protocol version {protocol!r}")
    sys_info = _unpickle(f, source)
    little_endian = (
        bool(sys_info.get("little_endian", True)) if isinstance(sys_info, dict) else True
    )
    storages: dict[str, _Storage] = {}
    obj = _unpickle(f, source, storages)
    keys = _unpickle(f, source)
    if not isinstance(keys, list):
        raise CheckpointFormatError(f"{source}: storage key list missing or malformed")
    for key in keys:
        key = str(key)
        if key not in storages:
            raise CheckpointFormatError(f"{source}: storage {key} listed but never referenced")
        storage = storages[key]
        header = f.read(8)
        if len(header) < 8:
            raise CheckpointFormatError(
                f"{source}: file ends before storage {key}; the file is truncated"
            )
        numel = int.from_bytes(header, "little" if little_endian else "big", signed=True)
        if numel != storage.numel:
            raise CheckpointFormatError(
                f"{source}: storage {key} records {numel} elements, the pickle says {storage.numel}"
            )
        raw = f.read(numel * storage.stype.dtype.itemsize)
        storage.data = _storage_array(raw, storage, little_endian, source)
    return _resolve(obj, source)


def _load_zip(path: Path, source: str):
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise CheckpointFormatError(
            f"{source}: damaged zip checkpoint ({exc}); the file is truncated?"
        ) from exc
    with zf:
        names = zf.namelist()
        pkl = [n for n in names if n == "data.pkl" or n.endswith("/data.pkl")]
        if len(pkl) != 1:
            raise CheckpointFormatError(
                f"{source}: zip checkpoint must hold exactly one data.pkl, found {pkl}"
            )
        prefix = pkl[0][: -len("data.pkl")]
        little_endian = True
        if prefix + "byteorder" in names:
            little_endian = zf.read(prefix + "byteorder").decode().strip() != "big"
        storages: dict[str, _Storage] = {}
        try:
            obj = _unpickle(zf.read(pkl[0]), source, storages)
            for key, storage in storages.items():
                name = f"{prefix}data/{key}"
                if name not in names:
                    raise CheckpointFormatError(f"{source}: storage record {name} is missing")
                storage.data = _storage_array(zf.read(name), storage, little_endian, source)
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise CheckpointFormatError(f"{source}: damaged zip checkpoint ({exc})") from exc
    return _resolve(obj, source)


def load(path: str | Path) -> Any:
    """Load a torch checkpoint (legacy or zip) as plain Python with tensors as numpy arrays.

    Raises FileNotFoundError if ``path`` is absent, :class:`UnsafeCheckpointError` if the pickle names
    a global outside the allow-list, :class:`CheckpointFormatError` for truncated/corrupt files.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    source = str(path)
    with open(path, "rb") as f:
        head = f.read(4)
    if head[:2] == b"PK":
        return _load_zip(path, source)
    if head[:1] != b"\x80":
        raise CheckpointFormatError(f"{source}: neither a zip nor a legacy pickle torch checkpoint")
    with open(path, "rb") as f:
        return _load_legacy(f, source)


def load_state_dict(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint that holds a flat state dict ``{name: array | plain value}``.

    Returns a plain ``dict`` in file order. A top-level ``{'state_dict': {...}}`` wrapper is unwrapped.
    """
    obj = load(path)
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(k, str) for k in obj):
        raise CheckpointFormatError(
            f"{path}: expected a state dict (mapping of names to tensors), got {type(obj).__name__}"
        )
    return dict(obj)
