"""The on-disk dataset format: a directory with one ``.npy`` per field and a ``manifest.json``.

Layout of a dataset directory ``DIR``::

    DIR/manifest.json                  written LAST: a dataset without it is unfinished
    DIR/<field>.<sha256[:16]>.npy      one array per field, leading axis = records

Array files are content-addressed (their name carries a prefix of their SHA-256), so writing a
new version of a dataset into ``DIR`` never touches the files the current manifest points to.
The manifest is then replaced atomically (temp file + rename): that rename is the commit point.
A writer killed at any moment leaves either the previous complete dataset or the new complete
one; files no manifest refers to are removed by the next successful write.

The manifest records the schema version, the kind (which fixes the per-record field schema),
task, seed, the generating config (a JSON dict, e.g. with the resolved gin text), counts,
resolved symbolic dimensions (``N`` points, ``P`` particles, ...), free-form ``meta`` (e.g.
``context_param_names``) and, per field, file name, shape, dtype and SHA-256.

``read_dataset`` validates everything and raises ``ValueError`` naming the problem.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import io
import json
import os
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from diffdef_jax import atomic

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
_LOCK = ".lock"


# --------------------------------------------------------------------------------------------
# Schemas
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FieldSpec:
    """Per-record shape (ints, or names of dimensions shared across fields) and dtype.

    ``finite``: every value must be finite (checked for floating fields on write and read).
    ``required``: the field must be present.
    """

    shape: tuple[int | str, ...]
    dtype: str
    finite: bool = True
    required: bool = True


@dataclass(frozen=True)
class Schema:
    """The fields of one dataset kind.

    ``prefixes`` maps a field-name prefix (e.g. ``"metric_"``) to the spec every field with that
    prefix must satisfy (any number of them, optional). ``required_meta`` lists keys of the
    manifest ``meta`` that must exist; ``meta_lengths`` maps such a key to the dimension name its
    list length must equal (e.g. ``context_param_names`` -> ``"C"``).
    """

    kind: str
    fields: Mapping[str, FieldSpec]
    prefixes: Mapping[str, FieldSpec] = field(default_factory=dict)
    required_meta: tuple[str, ...] = ()
    meta_lengths: Mapping[str, str] = field(default_factory=dict)

    def spec_for(self, name: str) -> FieldSpec | None:
        if name in self.fields:
            return self.fields[name]
        for prefix, spec in self.prefixes.items():
            if name.startswith(prefix) and len(name) > len(prefix):
                return spec
        return None


_F32, _I32 = "float32", "int32"

#: Training demonstrations: one record = one context with one expert strategy.
DEMOS = Schema(
    kind="demos",
    fields={
        "current": FieldSpec(("N", 3), _F32),  # initial partial-view cloud
        "context": FieldSpec(("M", 3), _F32),  # partial-view cloud of the tool / box
        "goal": FieldSpec(("N", 3), _F32),  # partial-view cloud of the final state
        "start_particles": FieldSpec(("P", 3), _F32),  # full particle state at the start
        "goal_particles": FieldSpec(("P", 3), _F32),  # ... and at the goal
        "context_params": FieldSpec(("C",), _F32),  # names: meta["context_param_names"]
        "mode": FieldSpec((), _I32),  # discrete strategy label; -1 for a continuous mode
        "mode_value": FieldSpec((), _F32),  # retraction direction angle / packaging yaw (rad)
        "context_id": FieldSpec((), _I32),  # index of the context within its split stream
        "actions": FieldSpec(("A", "G", 6), _F32, required=False),  # the expert's actions
    },
    prefixes={"metric_": FieldSpec((), _F32)},  # expert task metrics, e.g. metric_past_plane
    required_meta=("context_param_names",),
    meta_lengths={"context_param_names": "C"},
)

#: Test contexts: one record = one unseen context with the ground truth of EVERY mode (K).
DEMOS_TEST = Schema(
    kind="demos_test",
    fields={
        "current": FieldSpec(("N", 3), _F32),
        "context": FieldSpec(("M", 3), _F32),
        "goals": FieldSpec(("K", "N", 3), _F32),
        "start_particles": FieldSpec(("P", 3), _F32),
        "goal_particles": FieldSpec(("K", "P", 3), _F32),
        "context_params": FieldSpec(("C",), _F32),
        "modes": FieldSpec(("K",), _I32),
        "mode_values": FieldSpec(("K",), _F32),
        "context_id": FieldSpec((), _I32),
        "actions": FieldSpec(("K", "A", "G", 6), _F32, required=False),
    },
    prefixes={"metric_": FieldSpec(("K",), _F32)},
    required_meta=("context_param_names",),
    meta_lengths={"context_param_names": "C"},
)

#: Controller (DeformerNet) training pairs: a current cloud, the cloud after an action, the action.
CONTROLLER = Schema(
    kind="controller",
    fields={
        "current": FieldSpec(("N", 3), _F32),
        "goal": FieldSpec(("N", 3), _F32),
        "action": FieldSpec(("G", 6), _F32),  # translation (m) + rotation vector (rad)
        "grasp_points": FieldSpec(("G", 3), _F32, required=False),
        "context_id": FieldSpec((), _I32, required=False),
    },
    prefixes={"extra_": FieldSpec((), _F32)},
)

_SCHEMAS: dict[str, Schema] = {s.kind: s for s in (DEMOS, DEMOS_TEST, CONTROLLER)}


def register_schema(schema: Schema, *, replace: bool = False) -> None:
    """Make a new dataset kind known to ``write_dataset`` / ``read_dataset``."""
    if schema.kind in _SCHEMAS and not replace:
        raise ValueError(f"dataset kind {schema.kind!r} is already registered")
    _SCHEMAS[schema.kind] = schema


def get_schema(kind: str) -> Schema:
    try:
        return _SCHEMAS[kind]
    except KeyError:
        raise ValueError(
            f"unknown dataset kind {kind!r} (known: {', '.join(sorted(_SCHEMAS))})"
        ) from None


def validate_arrays(arrays: Mapping[str, np.ndarray], kind: str, where: str = "dataset") -> dict:
    """Check ``arrays`` against the schema of ``kind``; return the resolved dimensions.

    Raises ``ValueError`` naming the field for: unknown/missing fields, a different number of
    records across fields, zero records, wrong rank, a per-record shape that contradicts a fixed
    size or a dimension shared with another field, wrong dtype, NaN/Inf.
    """
    schema = get_schema(kind)
    if not arrays:
        raise ValueError(f"{where}: no arrays given")
    for name in arrays:
        if not re.fullmatch(r"[A-Za-z0-9_]+", name):
            raise ValueError(f"{where}: field name {name!r} must be [A-Za-z0-9_]+")
        if schema.spec_for(name) is None:
            known = sorted(schema.fields) + [p + "*" for p in schema.prefixes]
            raise ValueError(
                f"{where}: unknown field {name!r} for kind {kind!r} (known: {', '.join(known)})"
            )
    missing = [n for n, s in schema.fields.items() if s.required and n not in arrays]
    if missing:
        raise ValueError(f"{where}: kind {kind!r} requires field(s) {missing} (missing)")
    dims: dict[str, int] = {}
    dim_source: dict[str, str] = {}
    num = None
    for name in sorted(arrays):
        arr = arrays[name]
        spec = schema.spec_for(name)
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"{where}: field {name!r} is a {type(arr).__name__}, not an ndarray")
        if arr.ndim != len(spec.shape) + 1:
            raise ValueError(
                f"{where}: field {name!r} must have shape (records, {_fmt(spec.shape)}), "
                f"got {arr.shape}"
            )
        if num is None:
            num, first = arr.shape[0], name
        elif arr.shape[0] != num:
            raise ValueError(
                f"{where}: field {name!r} has {arr.shape[0]} records but {first!r} has {num}"
            )
        for axis, want in enumerate(spec.shape, start=1):
            got = arr.shape[axis]
            if isinstance(want, int):
                if got != want:
                    raise ValueError(
                        f"{where}: field {name!r} must have shape (records, {_fmt(spec.shape)}), "
                        f"got {arr.shape}"
                    )
            elif want in dims and dims[want] != got:
                raise ValueError(
                    f"{where}: dimension {want} is {got} in field {name!r} but "
                    f"{dims[want]} in field {dim_source[want]!r}"
                )
            else:
                dims.setdefault(want, got)
                dim_source.setdefault(want, name)
        if arr.dtype != np.dtype(spec.dtype):
            raise ValueError(f"{where}: field {name!r} must be {spec.dtype}, got {arr.dtype}")
        if spec.finite and np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
            bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
            raise ValueError(f"{where}: field {name!r} contains {bad} NaN/Inf values")
    if num == 0:
        raise ValueError(f"{where}: the dataset has zero records")
    for d, v in dims.items():
        if v == 0:
            raise ValueError(f"{where}: dimension {d} is 0 (field {dim_source[d]!r})")
    return dims


def _fmt(shape) -> str:
    return ", ".join(str(s) for s in shape)


# --------------------------------------------------------------------------------------------
# Manifest
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FileEntry:
    file: str
    shape: tuple[int, ...]
    dtype: str
    sha256: str
    bytes: int


@dataclass(frozen=True)
class Manifest:
    """What ``manifest.json`` holds. ``num_records`` is the length of every field's first axis."""

    kind: str
    task: str
    seed: int
    config: dict
    num_records: int
    dims: dict
    files: dict  # field -> FileEntry
    counts: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    @property
    def config_hash(self) -> str:
        return config_fingerprint(self.config)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["files"] = {k: dataclasses.asdict(v) for k, v in sorted(self.files.items())}
        d["config_hash"] = self.config_hash
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any], where: str = "manifest") -> Manifest:
        if not isinstance(d, Mapping):
            raise ValueError(f"{where}: expected a JSON object")
        version = d.get("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(
                f"{where}: dataset schema version {version!r} is not supported "
                f"(this code reads version {SCHEMA_VERSION}); regenerate the dataset"
            )
        try:
            files = {
                k: FileEntry(
                    file=str(v["file"]), shape=tuple(int(s) for s in v["shape"]),
                    dtype=str(v["dtype"]), sha256=str(v["sha256"]), bytes=int(v["bytes"]),
                )
                for k, v in d["files"].items()
            }
            return cls(
                kind=str(d["kind"]), task=str(d["task"]), seed=int(d["seed"]),
                config=dict(d["config"]), num_records=int(d["num_records"]),
                dims={str(k): int(v) for k, v in d["dims"].items()}, files=files,
                counts=dict(d.get("counts", {})), meta=dict(d.get("meta", {})),
                schema_version=int(version),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"{where}: malformed manifest ({type(e).__name__}: {e})") from None


def config_fingerprint(config: Mapping) -> str:
    """SHA-256 of the canonical JSON of a config dict (what ``ensure_dataset`` compares)."""
    text = json.dumps(_canonical(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _canonical(obj):
    """Round-trip through JSON so tuples/lists and numpy scalars compare equal."""
    return json.loads(json.dumps(obj, sort_keys=True, default=atomic._json_default))


# --------------------------------------------------------------------------------------------
# Write
# --------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _dir_lock(directory: Path) -> Iterator[None]:
    """An exclusive advisory lock so two writers never interleave in one dataset directory."""
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory / _LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def write_dataset(
    directory: str | os.PathLike, arrays: Mapping[str, Any], meta: Mapping
) -> Manifest:
    """Validate ``arrays`` (field -> (records, ...) array) and write them as a dataset.

    ``meta`` must hold ``kind``, ``task``, ``seed`` and ``config`` (a JSON-serialisable dict);
    optional ``counts`` (dict) and ``meta`` (dict, e.g. ``context_param_names``; the kind may
    require keys). Arrays are written first (content-addressed names), then the manifest
    atomically, then files no longer referenced are removed. Same inputs give byte-identical
    files. Returns the written ``Manifest``.
    """
    directory = Path(directory)
    for key in ("kind", "task", "seed", "config"):
        if key not in meta:
            raise ValueError(f"write_dataset: meta lacks {key!r}")
    kind = str(meta["kind"])
    if not isinstance(meta["config"], Mapping):
        raise ValueError("write_dataset: meta['config'] must be a dict")
    arrays = {k: np.ascontiguousarray(np.asarray(v)) for k, v in arrays.items()}
    dims = validate_arrays(arrays, kind, where=f"write_dataset({directory})")
    extra = dict(meta.get("meta", {}))
    _check_meta(get_schema(kind), extra, dims, f"write_dataset({directory})")
    num = next(iter(arrays.values())).shape[0]

    with _dir_lock(directory):
        entries = {}
        for name in sorted(arrays):
            data = _npy_bytes(arrays[name])
            digest = hashlib.sha256(data).hexdigest()
            fname = f"{name}.{digest[:16]}.npy"
            path = directory / fname
            if not (path.exists() and path.stat().st_size == len(data)
                    and atomic.sha256_file(path) == digest):
                atomic.write_bytes(path, data)
            entries[name] = FileEntry(
                file=fname, shape=tuple(arrays[name].shape), dtype=str(arrays[name].dtype),
                sha256=digest, bytes=len(data),
            )
        manifest = Manifest(
            kind=kind, task=str(meta["task"]), seed=int(meta["seed"]),
            config=_canonical(dict(meta["config"])), num_records=int(num), dims=dims,
            files=entries, counts=_canonical(dict(meta.get("counts", {}))),
            meta=_canonical(extra),
        )
        atomic.write_json(directory / MANIFEST, manifest.to_json())  # the commit point
        _collect_garbage(directory, {e.file for e in entries.values()})
    return manifest


def _check_meta(schema: Schema, extra: Mapping, dims: Mapping, where: str) -> None:
    for key in schema.required_meta:
        if key not in extra:
            raise ValueError(f"{where}: kind {schema.kind!r} requires meta[{key!r}]")
    for key, dim in schema.meta_lengths.items():
        if key in extra and dim in dims and len(extra[key]) != dims[dim]:
            raise ValueError(
                f"{where}: meta[{key!r}] has {len(extra[key])} entries but dimension {dim} "
                f"is {dims[dim]}"
            )


def _collect_garbage(directory: Path, keep: set[str]) -> None:
    """Remove array files and writer temp files that the committed manifest does not use."""
    for p in directory.iterdir():
        name = p.name
        stale_npy = name.endswith(".npy") and name not in keep
        stale_tmp = name.startswith(".") and name.endswith(".tmp")
        if p.is_file() and (stale_npy or stale_tmp):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()


# --------------------------------------------------------------------------------------------
# Read
# --------------------------------------------------------------------------------------------
def read_manifest(directory: str | os.PathLike) -> Manifest:
    """Read and check ``DIR/manifest.json`` (existence, JSON, schema version, known kind)."""
    directory = Path(directory)
    if not directory.exists():
        raise ValueError(f"dataset {directory}: directory does not exist")
    if not directory.is_dir():
        raise ValueError(f"dataset {directory}: not a directory")
    path = directory / MANIFEST
    if not path.exists():
        raise ValueError(
            f"dataset {directory}: no {MANIFEST} (an unfinished write, or not a dataset)"
        )
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"dataset {directory}: {MANIFEST} is not valid JSON ({e})") from None
    manifest = Manifest.from_json(raw, where=f"dataset {directory}: {MANIFEST}")
    get_schema(manifest.kind)
    return manifest


def read_dataset(
    directory: str | os.PathLike, verify: bool = True, fields: list[str] | None = None
) -> tuple[dict[str, np.ndarray], Manifest]:
    """Load a dataset; return ``(arrays, manifest)``.

    Always checks: manifest present and of this schema version, every file present with the
    recorded size, loadable by ``np.load``, shape and dtype as recorded, the kind's schema,
    NaN/Inf. ``verify=True`` also checks each file's SHA-256. ``fields`` loads only those fields
    (schema checks then cover only the loaded ones).
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    where = f"dataset {directory}"
    names = sorted(manifest.files) if fields is None else list(fields)
    arrays = {}
    for name in names:
        if name not in manifest.files:
            have = ", ".join(sorted(manifest.files))
            raise ValueError(f"{where}: no field {name!r} (has: {have})")
        e = manifest.files[name]
        if Path(e.file).name != e.file:
            raise ValueError(f"{where}: manifest file name {e.file!r} of {name!r} is not plain")
        path = directory / e.file
        if not path.exists():
            raise ValueError(f"{where}: file {e.file} of field {name!r} is missing")
        size = path.stat().st_size
        if size != e.bytes:
            raise ValueError(
                f"{where}: file {e.file} of field {name!r} is truncated or altered "
                f"({size} bytes, manifest says {e.bytes})"
            )
        data = path.read_bytes()
        if verify and hashlib.sha256(data).hexdigest() != e.sha256:
            raise ValueError(
                f"{where}: file {e.file} of field {name!r} is corrupted (checksum mismatch)"
            )
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as ex:
            raise ValueError(f"{where}: cannot load {e.file} of field {name!r} ({ex})") from None
        if tuple(arr.shape) != e.shape or str(arr.dtype) != e.dtype:
            raise ValueError(
                f"{where}: field {name!r} is {arr.dtype}{list(arr.shape)} but the manifest says "
                f"{e.dtype}{list(e.shape)}"
            )
        if e.shape[:1] != (manifest.num_records,):
            raise ValueError(
                f"{where}: field {name!r} has {e.shape[0] if e.shape else 0} records, "
                f"manifest says {manifest.num_records}"
            )
        arrays[name] = arr
    if fields is None:
        dims = validate_arrays(arrays, manifest.kind, where=where)
        if dims != manifest.dims:
            raise ValueError(f"{where}: dimensions {dims} differ from the manifest {manifest.dims}")
        _check_meta(get_schema(manifest.kind), manifest.meta, dims, where)
    else:
        _validate_partial(arrays, manifest, where)
    return arrays, manifest


def _validate_partial(arrays, manifest: Manifest, where: str) -> None:
    schema = get_schema(manifest.kind)
    for name, arr in arrays.items():
        spec = schema.spec_for(name)
        if spec is None:
            raise ValueError(f"{where}: unknown field {name!r} for kind {manifest.kind!r}")
        want = tuple(manifest.dims.get(s, -1) if isinstance(s, str) else s for s in spec.shape)
        if arr.shape[1:] != want or arr.dtype != np.dtype(spec.dtype):
            raise ValueError(
                f"{where}: field {name!r} is {arr.dtype}{list(arr.shape)}, schema wants "
                f"{spec.dtype}(records, {_fmt(want)})"
            )
        if spec.finite and np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: field {name!r} contains NaN/Inf values")


def is_complete(directory: str | os.PathLike, verify: bool = True) -> bool:
    """True when ``directory`` holds a dataset that ``read_dataset`` accepts."""
    try:
        read_dataset(directory, verify=verify)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# Reuse
# --------------------------------------------------------------------------------------------
#: Names a dataset directory holds besides its manifest: content-addressed arrays, the
#: writers' lock and temporary files.
_DATASET_ENTRY = re.compile(r"^(\w+\.[0-9a-f]{16}\.npy|\..+\.tmp|" + re.escape(_LOCK) + ")$")


def _config_diff(old: Mapping, new: Mapping, limit: int = 4) -> str:
    """``key: old -> new`` for the top-level entries of two dataset configs that differ."""
    a, b = _canonical(dict(old)), _canonical(dict(new))
    parts = []
    for key in sorted(set(a) | set(b)):
        if a.get(key) == b.get(key):
            continue
        x, y = json.dumps(a.get(key)), json.dumps(b.get(key))
        parts.append(f"{key}: {x} -> {y}" if len(x) + len(y) <= 60 else f"{key} differs")
    more = f", and {len(parts) - limit} more" if len(parts) > limit else ""
    return ", ".join(parts[:limit]) + more if parts else "another config"


def check_replace(
    directory: str | os.PathLike,
    config: Mapping,
    *,
    replace: bool = False,
    what: str = "dataset",
    hint: str = "pass --overwrite to replace it, or choose another directory",
) -> str:
    """What writing a dataset made from ``config`` into ``directory`` would do, checked before
    anything is generated: ``"build"`` (absent, empty or an unfinished write), ``"reuse"`` (a
    dataset made from ``config``: ``ensure_dataset`` returns it, or rebuilds the same one if
    its files are damaged) or ``"replace"`` (a dataset made from another config, or whose
    manifest cannot be read: only with ``replace=True``, else a one-line ValueError saying what
    differs and ``hint``). A non-empty directory that is not a dataset is always refused (its
    ``.npy`` files would be collected as garbage)."""
    directory = Path(directory)
    if not directory.is_dir():
        return "build"
    names = [p.name for p in directory.iterdir()]
    if MANIFEST not in names:
        foreign = sorted(n for n in names if not _DATASET_ENTRY.match(n))
        if foreign:
            raise ValueError(f"{what} {directory}: exists and is not a dataset directory (it "
                             f"holds {foreign[0]!r} and no {MANIFEST}); choose another directory")
        return "build"
    try:
        manifest = read_manifest(directory)
    except ValueError as e:
        if replace:
            return "replace"
        raise ValueError(f"{what} {directory}: its {MANIFEST} cannot be read ({e}); {hint}") \
            from None
    if manifest.config_hash == config_fingerprint(config):
        return "reuse"
    if replace:
        return "replace"
    raise ValueError(f"{what} {directory}: holds a dataset of {manifest.num_records} records made "
                     f"with other arguments ({_config_diff(manifest.config, config)}); {hint}")


def ensure_dataset(
    directory: str | os.PathLike,
    config: Mapping,
    build_fn: Callable[[], tuple[Mapping[str, Any], Mapping]],
    *,
    log: Callable[[str], None] | None = None,
    replace: bool = True,
) -> tuple[dict[str, np.ndarray], Manifest]:
    """Return the dataset in ``directory`` if it is complete and was made from ``config``.

    Otherwise call ``build_fn() -> (arrays, meta)`` (``meta`` as for ``write_dataset`` without
    ``config``, which is set to ``config`` here), write it and return it. A missing, unfinished,
    corrupted or differently-configured dataset is rebuilt; the write is crash-safe, so an
    interrupted rebuild never leaves a dataset that looks complete with the wrong contents.
    ``replace=False``: a dataset of another config (or an unreadable manifest) is refused
    instead (:func:`check_replace`), before ``build_fn`` runs.
    """
    directory = Path(directory)
    say = log or (lambda s: None)
    if not replace:
        check_replace(directory, config, replace=False)
    want = config_fingerprint(config)
    if (directory / MANIFEST).exists():
        try:
            arrays, manifest = read_dataset(directory)
        except ValueError as e:
            say(f"rebuilding {directory}: {e}")
        else:
            if manifest.config_hash == want:
                say(f"reusing {directory} ({manifest.num_records} records)")
                return arrays, manifest
            say(f"rebuilding {directory}: it was made with a different config")
    arrays, meta = build_fn()
    meta = {**dict(meta), "config": dict(config)}
    write_dataset(directory, arrays, meta)
    return read_dataset(directory)


def record(arrays: Mapping[str, np.ndarray], index: int) -> dict[str, np.ndarray]:
    """One record (index along the leading axis) of every field; IndexError-safe ValueError."""
    n = len(next(iter(arrays.values())))
    if not -n <= index < n:
        raise ValueError(f"record index {index} out of range for {n} records")
    return {k: v[index] for k, v in arrays.items()}
