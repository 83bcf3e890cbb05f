"""Read PyTorch `.pth` / `.pt` files without running their code: `read_torch_file` for every release layout.

State dicts (plain, ``{'state_dict': ...}``, ``module.``-prefixed) go through
``torch.load(weights_only=True)``. Several released anchor weights are whole pickled `nn.Module`s instead
(GR-ConvNet's ``epoch_30_iou_0.97``, GG-CNN's ``ggcnn_epoch_23_cornell``); unpickling one the usual way
imports the upstream classes and lets the pickle call whatever it names. Here instead:

1. `pickle_globals` lists every global the file's pickle names by disassembling it (`pickletools`; nothing
   runs), once per file, for both torch formats: zip (``*/data.pkl`` + ``*/data/<key>``) and legacy (four
   pickles, then the storages' raw bytes).
2. A global must be a tensor-rebuild global (`REBUILD_GLOBALS`, a subset of torch's ``weights_only``
   allowlist) or a *module class*: a class of ``torch.nn.modules.*`` / ``torch.nn.backends.*`` or of an
   anchor's package (`ANCHOR_PACKAGES`). Anything else is refused with one line naming it.
3. `load_module_file` unpickles with a restricted `pickle.Unpickler` whose ``find_class`` returns only inert
   objects of this module: a `StandIn` per module class (``__setstate__`` stores the dict), and for the
   rebuild globals functions that record (storage, offset, size, stride). No callable of torch, of the
   upstream code or of the file is reachable. The storages' bytes are then read as numpy arrays. (torch's
   ``weights_only`` loader refuses the legacy format's ``('module', cls, ...)`` persistent ids that every
   legacy whole-module file holds, so it cannot be the reader here.)
4. `module_tree` walks the stand-ins (``_parameters``, ``_buffers``, ``_modules``) into a flat state dict
   and each module's plain attributes (kernel sizes, dropout flags, ...), which `torch_import` reads build
   overrides from.

Pickled modules need only numpy; torch is imported only to read a state-dict file.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import keyword
import os
import pickle
import pickletools
import sys
import zipfile
import zlib
from typing import Any, Mapping

import numpy as np

# Upstream packages whose classes may appear in a pickled anchor model (mapped to inert stand-ins):
# GR-ConvNet `inference.models.*`, GG-CNN `models.*`, ASGNet / PFENet / SCL / FSG-Net `model.*`.
ANCHOR_PACKAGES = ("inference", "models", "model")
TORCH_MODULE_PACKAGES = ("torch.nn.modules.", "torch.nn.backends.", "torch.nn.parallel.")
_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}  # protocol-2 names, as pickle maps them


def _storage_dtypes() -> dict[str, np.dtype]:
    import ml_dtypes

    kinds = {"Double": np.float64, "Float": np.float32, "Half": np.float16, "BFloat16": ml_dtypes.bfloat16,
             "Long": np.int64, "Int": np.int32, "Short": np.int16, "Char": np.int8, "Byte": np.uint8,
             "Bool": np.bool_, "ComplexDouble": np.complex128, "ComplexFloat": np.complex64}
    return {f"torch.{k}Storage": np.dtype(v) for k, v in kinds.items()}


@dataclasses.dataclass(frozen=True)
class _StorageType:
    dtype: np.dtype


class _Storage:
    """A storage named by the pickle; `data` (a 1-D numpy array) is filled once the bytes are read."""

    def __init__(self, dtype: np.dtype, key: str, numel: int):
        self.dtype, self.key, self.numel, self.data = dtype, key, int(numel), None


@dataclasses.dataclass
class _TensorRef:
    storage: Any  # _Storage, or (_Storage, element offset) for a legacy storage view
    offset: int
    size: tuple
    stride: tuple

    def array(self) -> np.ndarray:
        base, extra = (self.storage if isinstance(self.storage, tuple) else (self.storage, 0))
        data = base.data
        itemsize = data.dtype.itemsize
        strides = tuple(int(s) * itemsize for s in self.stride)
        start = extra + int(self.offset)
        if self.size and 0 not in self.size:
            last = start + sum((int(n) - 1) * int(s) for n, s in zip(self.size, self.stride))
            if start < 0 or last >= data.size:
                raise ValueError(f"tensor of size {tuple(self.size)} runs past its storage {base.key}")
        view = np.lib.stride_tricks.as_strided(data[start:], tuple(int(n) for n in self.size), strides)
        return np.array(view)  # a copy: contiguous, owns its memory


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    return _TensorRef(storage, storage_offset, tuple(size), tuple(stride))


def _rebuild_parameter(data, *_ignored):
    return data


def _rebuild_from_type_v2(func, _new_type, args, _state):
    return func(*args)  # `func` came through find_class, so it is one of ours


class StandIn:
    """An inert stand-in for a pickled module class: keeps the pickled attributes, runs nothing."""

    pickled_class = ""

    def __init__(self, *args, **kwargs):  # a REDUCE of the class: keep the arguments, nothing else
        self.__dict__["_pickle_args"] = (args, kwargs)

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slot dict)
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, dict):
            self.__dict__.update(state)
        else:
            self.__dict__["_pickle_state"] = state

    def __repr__(self):
        return f"<stand-in for {self.pickled_class}>"


def _rebuild_globals() -> dict[str, Any]:
    """The non-module globals a module pickle may name -> the inert object find_class returns for it."""
    out: dict[str, Any] = {
        "collections.OrderedDict": collections.OrderedDict, "builtins.set": set, "builtins.frozenset": frozenset,
        "torch._tensor._rebuild_from_type_v2": _rebuild_from_type_v2,
        "torch._utils._rebuild_parameter": _rebuild_parameter,
        "torch._utils._rebuild_parameter_with_state": _rebuild_parameter,
        "torch._utils._rebuild_tensor": _rebuild_tensor,
        "torch._utils._rebuild_tensor_v2": _rebuild_tensor,
        "torch.device": lambda *args: ":".join(str(a) for a in args),  # e.g. DataParallel's device, as text
    }
    out.update({name: _StorageType(dtype) for name, dtype in _storage_dtypes().items()})
    return out


REBUILD_GLOBALS = frozenset(_rebuild_globals())


@dataclasses.dataclass(frozen=True)
class PickledModule:
    """One module of a pickled model: its upstream class path and its plain (non-tensor) attributes."""

    class_name: str
    attributes: dict[str, Any]


def is_module_class(name: str) -> bool:
    """A global that may be a module class: in torch.nn.modules / backends, or a class of an anchor package."""
    if name.startswith(TORCH_MODULE_PACKAGES):
        return True
    parts = name.split(".")
    return (len(parts) >= 2 and parts[0] in ANCHOR_PACKAGES and parts[-1][:1].isupper()
            and all(p.isidentifier() and not keyword.iskeyword(p) for p in parts))


def _global_name(module: str, name: str) -> str:
    return f"{_PY2_MODULES.get(module, module)}.{name}"


def refusal(path: str, names) -> ValueError:
    return ValueError(f"{path}: refusing to load: it pickles {', '.join(sorted(names))}, which "
                      f"{'is' if len(names) == 1 else 'are'} neither a tensor nor a module class "
                      f"(nothing from the file was run)")


def _main_pickle(path: str) -> tuple[bytes, zipfile.ZipFile | None, str]:
    """(bytes to unpickle, open zip or None, zip record prefix) of a torch file; a damaged or truncated file
    is one ValueError line naming it."""
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"PK\x03\x04":  # torch's own test: a zip's local-file header first
                f.seek(0)
                return f.read(), None, ""
        z = zipfile.ZipFile(path)
        names = [n for n in z.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
        if not names:
            raise ValueError(f"{path} is a zip file without data.pkl: not a torch.save file")
        return z.read(names[0]), z, names[0][: -len("data.pkl")]
    except (zipfile.BadZipFile, EOFError, zlib.error) as err:
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: a truncated or damaged zip file "
                         f"({type(err).__name__}: {err})") from None
    except OSError as err:
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: {err}") from None


def pickle_globals(path: str | os.PathLike) -> set[str]:
    """Every global ``module.name`` the file's pickles name (GLOBAL / INST opcodes), found by disassembly.

    Legacy files hold four pickles in a row (magic number, protocol, system info, the object); the scan
    stops at the first thing after the first pickle that is not a pickle. A first pickle that does not
    disassemble (an unknown opcode, a cut) is one ValueError line naming the file. STACK_GLOBAL (protocol 4+)
    names its global through the stack; `load_module_file`'s find_class still gates it.
    """
    path = os.fspath(path)
    data, z, _ = _main_pickle(path)
    if z is not None:
        z.close()
    stream = io.BytesIO(data)
    found: set[str] = set()
    for i in range(1 if z is not None else 4):
        try:
            for op, arg, _pos in pickletools.genops(stream):
                if op.name in ("GLOBAL", "INST"):
                    found.add(_global_name(*str(arg).split(" ", 1)))
                elif op.name in ("STACK_GLOBAL", "OBJ"):
                    found.add(f"<{op.name}>")
        except Exception as err:  # noqa: BLE001 - pickletools raises ValueError and others on bad bytes
            if i == 0:
                raise ValueError(f"{path} is not a readable PyTorch checkpoint: its pickle does not parse "
                                 f"({err})") from None
            break  # the legacy format's raw storage bytes, or a file of one pickle
    return found


def module_classes(names: set[str]) -> list[str]:
    return sorted(n for n in names if is_module_class(n))


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, path: str, storages: dict[str, _Storage]):
        super().__init__(file)
        self.path, self.storages = path, storages
        self.rebuild = _rebuild_globals()
        self.stand_ins: dict[str, type] = {}

    def find_class(self, module, name):
        full = _global_name(module, name)
        if full in self.rebuild:
            return self.rebuild[full]
        if is_module_class(full):
            if full not in self.stand_ins:
                self.stand_ins[full] = type(name, (StandIn,), {"pickled_class": full, "__module__": __name__})
            return self.stand_ins[full]
        raise refusal(self.path, [full])

    def persistent_load(self, pid):
        if not isinstance(pid, tuple) or not pid:
            raise ValueError(f"{self.path}: unexpected persistent id {pid!r} in its pickle")
        kind = pid[0].decode("ascii") if isinstance(pid[0], bytes) else pid[0]
        if kind == "module":  # legacy: ('module', class, source file, source); the class is a stand-in
            return pid[1]
        if kind != "storage" or len(pid) < 5 or not isinstance(pid[1], _StorageType):
            raise ValueError(f"{self.path}: unexpected persistent id {kind!r} in its pickle")
        key = pid[2].decode("ascii") if isinstance(pid[2], bytes) else str(pid[2])
        storage = self.storages.setdefault(key, _Storage(pid[1].dtype, key, pid[4]))
        view = pid[5] if len(pid) > 5 else None  # legacy storage views: (view key, offset, size)
        return (storage, int(view[1])) if view else storage


def _little_endian(raw: bytes, dtype: np.dtype, numel: int) -> np.ndarray:
    """torch writes storages little-endian, on every host."""
    arr = np.frombuffer(raw, dtype, count=numel)
    return arr.byteswap() if sys.byteorder != "little" else arr


def _read_legacy_storages(path: str, f: io.BytesIO, storages: dict[str, _Storage]) -> None:
    """After a legacy file's object pickle: a pickled list of storage keys, then per key numel + raw bytes."""
    keys = _RestrictedUnpickler(f, path, storages).load()
    for key in keys:
        s = storages.get(str(key))
        if s is None:
            raise ValueError(f"{path}: storage {key!r} is listed but no tensor uses it")
        numel = int(np.frombuffer(f.read(8), "<i8")[0])
        raw = f.read(numel * s.dtype.itemsize)
        if len(raw) != numel * s.dtype.itemsize:
            raise ValueError(f"{path} is truncated (storage {key})")
        s.data = _little_endian(raw, s.dtype, numel)


def _read_zip_storages(path: str, z: zipfile.ZipFile, prefix: str, storages: dict[str, _Storage]) -> None:
    for key, s in storages.items():
        try:
            raw = z.read(f"{prefix}data/{key}")
        except KeyError:
            raise ValueError(f"{path}: storage data/{key} is missing") from None
        s.data = _little_endian(raw, s.dtype, s.numel)


def _resolve(obj: Any, seen: dict[int, Any]) -> Any:
    """Replace every _TensorRef in the unpickled object (stand-in attributes, dicts, lists) by its array."""
    if id(obj) in seen:
        return seen[id(obj)]
    if isinstance(obj, _TensorRef):
        seen[id(obj)] = out = obj.array()
        return out
    if isinstance(obj, StandIn):
        seen[id(obj)] = obj
        for k, v in list(vars(obj).items()):
            vars(obj)[k] = _resolve(v, seen)
        return obj
    if isinstance(obj, dict):
        seen[id(obj)] = obj
        for k in list(obj):
            obj[k] = _resolve(obj[k], seen)
        return obj
    if isinstance(obj, (list, tuple)):
        items = [_resolve(v, seen) for v in obj]
        return items if isinstance(obj, list) else tuple(items)
    return obj


def load_module_file(path: str | os.PathLike, names: set[str] | None = None) -> Any:
    """Unpickle a torch.save file with the restricted unpickler: module classes become `StandIn`s, tensors
    numpy arrays. `names`: the file's `pickle_globals` when the caller has scanned it already. Refused
    globals and malformed files raise one-line ValueErrors naming the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (PyTorch checkpoint) does not exist")
    refused = sorted(n for n in (pickle_globals(path) if names is None else names)
                     if not n.startswith("<") and n not in REBUILD_GLOBALS and not is_module_class(n))
    if refused:
        raise refusal(path, refused)
    data, z, prefix = _main_pickle(path)
    storages: dict[str, _Storage] = {}
    f = io.BytesIO(data)
    try:
        if z is None:  # legacy: magic number, protocol version, system info, then the object
            for _ in range(3):
                _RestrictedUnpickler(f, path, storages).load()
            obj = _RestrictedUnpickler(f, path, storages).load()
            _read_legacy_storages(path, f, storages)
        else:
            with z:
                obj = _RestrictedUnpickler(f, path, storages).load()
                _read_zip_storages(path, z, prefix, storages)
        return _resolve(obj, {})
    except ValueError:
        raise
    except Exception as err:  # a malformed pickle: one line, the file named
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: {type(err).__name__}: {err}") from None


def _plain(value: Any) -> bool:
    if isinstance(value, (bool, int, float, str, type(None))):
        return True
    return isinstance(value, (tuple, list)) and all(_plain(v) for v in value)


def module_tree(root: StandIn) -> tuple[dict[str, np.ndarray], dict[str, PickledModule]]:
    """(state dict {key: array}, {module path: PickledModule}) of a pickled module tree ('' = the root).

    The state dict is what ``root.state_dict()`` would be: parameters and persistent buffers, None skipped.
    """
    state: dict[str, np.ndarray] = {}
    modules: dict[str, PickledModule] = {}

    def visit(mod: StandIn, path: str) -> None:
        d = vars(mod)
        prefix = f"{path}." if path else ""
        non_persistent = set(d.get("_non_persistent_buffers_set") or ())
        for k, v in (d.get("_parameters") or {}).items():
            if v is not None:
                state[prefix + k] = v
        for k, v in (d.get("_buffers") or {}).items():
            if v is not None and k not in non_persistent:
                state[prefix + k] = v
        attrs = {k: v for k, v in d.items() if not k.startswith("_") and _plain(v)}
        modules[path] = PickledModule(type(mod).pickled_class, attrs)
        for k, child in (d.get("_modules") or {}).items():
            if isinstance(child, StandIn):
                visit(child, prefix + k)

    while root.pickled_class.endswith("DataParallel") and isinstance(vars(root).get("_modules", {}).get("module"),
                                                                    StandIn):
        root = vars(root)["_modules"]["module"]  # a pickled (Distributed)DataParallel wrapper: its module
    visit(root, "")
    return state, modules


# ------------------------------------------------------------------------------ any .pth file: read_torch_file


def normalise_keys(tree: Mapping[str, Any]) -> dict[str, Any]:
    """Keys without DataParallel's ``module.`` prefix (state dicts and pickled module paths alike)."""
    return {(k[len("module."):] if isinstance(k, str) and k.startswith("module.") else k): v for k, v in tree.items()}


def to_numpy(value: Any) -> np.ndarray:
    """A torch tensor or array-like as a numpy array of its own dtype (no torch import needed)."""
    return np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value)


@dataclasses.dataclass(frozen=True)
class TorchFile:
    """What a `.pth` file holds: its flat state dict, and for a pickled `nn.Module` its module tree."""

    state_dict: dict[str, np.ndarray]
    modules: dict[str, Any] | None = None  # {module path: PickledModule}; None for a state dict

    @property
    def class_name(self) -> str | None:
        """The pickled root module's upstream class path (None for a state dict)."""
        return self.modules[""].class_name if self.modules and "" in self.modules else None


def _torch_load_safe(path: str, names: set[str]) -> Any:
    """``torch.load(weights_only=True)``; its refusals as one line naming the globals the scan found."""
    try:
        import torch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("reading .pth state dicts needs PyTorch: pip install 'fsg_jax[torch]'") from err
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        unknown = sorted(n for n in names if n not in REBUILD_GLOBALS)
        if unknown:
            raise refusal(path, unknown) from None
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: "
                         f"{lines[0] if lines else type(err).__name__}") from None


def read_torch_file(path: str | os.PathLike) -> TorchFile:
    """Read a `.pth` / `.pt` file of any release layout without running code from it.

    Layouts: a state dict, ``{'state_dict': ...}`` (ASGNet / PFENet), DataParallel ``module.`` prefixes, and
    a whole pickled ``nn.Module`` (zip or legacy format; GR-ConvNet, GG-CNN). The pickle is scanned once
    (`pickle_globals`); state dicts then go through ``torch.load(weights_only=True)``, modules
    through `torch_pickle`'s restricted unpickler. Unreadable or refused files raise one line naming the file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (PyTorch checkpoint) does not exist")
    names = pickle_globals(path)
    if module_classes(names) or any(n.startswith("<") for n in names):
        obj = load_module_file(path, names)
    else:
        obj = _torch_load_safe(path, names)
    wrapped = obj.get("state_dict") if isinstance(obj, Mapping) else None
    if isinstance(wrapped, (Mapping, StandIn)):  # {'state_dict': ..., 'epoch': ...}
        obj = wrapped
    modules = None
    if isinstance(obj, StandIn):
        obj, modules = module_tree(obj)
        modules = normalise_keys(modules)
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path} holds a {type(obj).__name__}, neither a state_dict nor a pickled nn.Module")
    for key, value in obj.items():
        if not isinstance(key, str) or not (hasattr(value, "shape") or hasattr(value, "detach")):
            raise ValueError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor; not a state_dict")
    return TorchFile({k: to_numpy(v) for k, v in normalise_keys(obj).items()}, modules)
