"""Shard files: deterministic, atomically written `.npz` archives.

Format: a standard uncompressed NumPy `.npz` (a zip of `.npy` arrays), readable with `np.load`,
plus one entry `meta.json` (UTF-8 JSON: format version, split, shard index, seed, config). Entries
are written in sorted order with a fixed zip timestamp, so the same arrays give the same bytes.
A shard is written to `NAME.tmp-PID` and renamed into place, so an interrupted writer leaves no
partial file under a shard's name; a reader verifies every entry's CRC.
"""

from __future__ import annotations

import glob
import io
import json
import os
import socket
import zipfile

import numpy as np

from ffan_jax.errors import InputError, MissingFileError

FORMAT_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)

__all__ = ["FORMAT_VERSION", "ShardError", "clear_stale_temp_files", "read_shard", "write_shard"]


class ShardError(InputError):
    """A shard file is missing entries, truncated or corrupt. The message names the file."""


def _tmp_name(path: str) -> str:
    return f"{path}.tmp-{socket.gethostname()}-{os.getpid()}"


def clear_stale_temp_files(directory: str) -> int:
    """Remove temp files left by killed writers on this host (never another host's, nor a live
    process's, so jobs sharing a directory do not disturb each other). Returns the count."""
    host = socket.gethostname()
    removed = 0
    for p in glob.glob(os.path.join(directory, f"*.tmp-{host}-*")):
        pid = p.rsplit("-", 1)[-1]
        try:
            os.kill(int(pid), 0)
            continue  # still running
        except (ValueError, ProcessLookupError):
            pass
        except PermissionError:
            continue
        os.remove(p)
        removed += 1
    return removed


def write_shard(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays and meta to `path` atomically and deterministically."""
    tmp = _tmp_name(path)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(
                    buf, np.ascontiguousarray(arrays[name]), allow_pickle=False
                )
                zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE), buf.getvalue())
            body = json.dumps({"format_version": FORMAT_VERSION, **meta}, sort_keys=True)
            zf.writestr(zipfile.ZipInfo("meta.json", date_time=_ZIP_DATE), body.encode())
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_shard(path: str, keys: tuple[str, ...] | None = None) -> tuple[dict, dict]:
    """Read (arrays, meta) from a shard, raising ShardError naming the file on any defect."""
    if not os.path.exists(path):
        raise MissingFileError(f"shard {path} not found")
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            if bad is not None:
                raise ShardError(f"shard {path}: entry {bad} fails its CRC check")
            names = zf.namelist()
            if "meta.json" not in names:
                raise ShardError(f"shard {path}: no meta.json entry")
            meta = json.loads(zf.read("meta.json"))
            if meta.get("format_version") != FORMAT_VERSION:
                raise ShardError(
                    f"shard {path}: format version {meta.get('format_version')} != {FORMAT_VERSION}"
                )
            wanted = [n[:-4] for n in names if n.endswith(".npy")]
            if keys is not None:
                missing = set(keys) - set(wanted)
                if missing:
                    raise ShardError(f"shard {path}: missing arrays {sorted(missing)}")
                wanted = list(keys)
            arrays = {}
            for k in wanted:
                with zf.open(f"{k}.npy") as f:
                    arrays[k] = np.lib.format.read_array(io.BytesIO(f.read()), allow_pickle=False)
    except ShardError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        raise ShardError(f"shard {path} is truncated or corrupt: {e}") from e
    return arrays, meta
