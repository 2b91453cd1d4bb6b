"""``diffdef export DATASET --index I --field goal --format ply|npy --out F``: one record's field.

A cloud field of a record is ``(N, 3)``; a test-set field with one axis per mode (``goals``,
``(K, N, 3)``) needs ``--mode k`` for PLY (``.npy`` without ``--mode`` writes all modes).
``--mode`` is refused for a field without a mode axis (its schema's first dimension is not K)
and outside ``0..K-1``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from diffdef_jax import atomic
from diffdef_jax.clouds import write_ply
from diffdef_jax.data.store import read_dataset, read_manifest


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="write one field of one dataset record as .ply or .npy",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", help="dataset directory (with manifest.json)")
    p.add_argument("--index", type=int, required=True, help="record index")
    p.add_argument("--field", default="goal", help="field name (default: goal)")
    p.add_argument("--mode", type=int, default=None,
                   help="mode index for per-mode fields of a test set, e.g. goals (K, N, 3)")
    p.add_argument("--format", choices=("ply", "npy"), default=None,
                   help="output format (default: from the --out suffix)")
    p.add_argument("--out", required=True, help="output file")
    p.set_defaults(func=run)


def export_field(dataset, index: int, field: str, out, fmt: str | None = None,
                 mode: int | None = None) -> Path:
    """Write ``field`` of record ``index`` of ``dataset`` to ``out``; return the path."""
    from diffdef_jax import validate
    from diffdef_jax.data.store import get_schema

    out = validate.probe_output_file(out)
    fmt = fmt or out.suffix.lower().lstrip(".")
    if fmt not in ("ply", "npy"):
        raise ValueError(f"unknown format {fmt!r}: use --format ply or npy (or an .ply/.npy --out)")
    manifest = read_manifest(dataset)
    if field not in manifest.files:
        raise ValueError(
            f"dataset {dataset} has no field {field!r} "
            f"(fields: {', '.join(sorted(manifest.files))})"
        )
    n = manifest.num_records
    if not 0 <= index < n:
        raise ValueError(f"--index {index} out of range: the dataset has {n} records (0..{n - 1})")
    if mode is not None:  # before reading: only a field whose first record axis is the modes'
        spec = get_schema(manifest.kind).spec_for(field)
        shape = tuple(manifest.files[field].shape[1:])
        if spec is None or not spec.shape or spec.shape[0] != "K":
            raise ValueError(f"--mode {mode}: field {field!r} has no mode axis (a record's "
                             f"{field} is {shape}); drop --mode")
        if not 0 <= mode < shape[0]:
            raise ValueError(f"--mode {mode} out of range: field {field!r} has {shape[0]} modes "
                             f"(0..{shape[0] - 1})")
    arrays, manifest = read_dataset(dataset, fields=[field])
    value = arrays[field][index]
    if mode is not None:
        value = value[mode]
    if fmt == "ply":
        if value.ndim != 2 or value.shape[-1] != 3:
            hint = " (pass --mode k)" if value.ndim == 3 else ""
            raise ValueError(
                f"field {field!r} of a record has shape {value.shape}: PLY needs (N, 3){hint}"
            )
        write_ply(out, value)
    else:
        atomic.write_npy(out, value)
    return out


def run(args) -> int:
    out = export_field(args.dataset, args.index, args.field, args.out, args.format, args.mode)
    print(out)
    return 0
