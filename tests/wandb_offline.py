"""Read an offline wandb run's ``run-*.wandb`` file back (config and summary), as the wandb
servers would after a sync: what a test checks the dashboard will show.

The file is wandb's record log: a 7-byte header (``:W&B``, magic 0xBEE1, version 0), then
LevelDB-log-style 32 KiB blocks of chunks, each with a 7-byte header (crc32, length,
type: 1 full, 2 first, 3 middle, 4 last) holding one serialised ``wandb_internal_pb2.Record``.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

BLOCK = 32 * 1024
HEADER = 7


def records(path: Path) -> list[bytes]:
    data = Path(path).read_bytes()
    assert data[:4] == b":W&B", f"{path}: not a wandb record log"
    out, pending, pos = [], b"", HEADER
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # the block's tail is padding
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos:pos + HEADER])
        chunk = data[pos + HEADER:pos + HEADER + length]
        pos += HEADER + length
        if kind == 0 and length == 0:
            pos += BLOCK - pos % BLOCK if pos % BLOCK else 0
            continue
        if kind == 1:
            out.append(chunk)
        elif kind == 2:
            pending = chunk
        elif kind == 3:
            pending += chunk
        elif kind == 4:
            out.append(pending + chunk)
            pending = b""
    return out


def read_offline_run(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(config, summary) of the single offline run under ``run_dir/wandb``; the config with
    wandb's own ``_wandb`` entry dropped, the summary's last value of each key."""
    from wandb.proto import wandb_internal_pb2 as pb

    files = sorted(Path(run_dir).glob("wandb/offline-run-*/run-*.wandb"))
    assert files, f"{run_dir}: no offline wandb run"
    config: dict[str, Any] = {}
    summary: dict[str, Any] = {}
    for f in files:
        for raw in records(f):
            r = pb.Record()
            r.ParseFromString(raw)
            kind = r.WhichOneof("record_type")
            if kind == "config":
                for item in r.config.update:
                    config[item.key] = json.loads(item.value_json)
            elif kind == "summary":
                for item in r.summary.update:
                    key = "/".join(item.nested_key) if item.nested_key else item.key
                    summary[key] = json.loads(item.value_json)
    config.pop("_wandb", None)
    return config, summary
