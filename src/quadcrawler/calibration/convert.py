"""The decoded bus log in the formats the ecosystem reads: MCAP (JSON channels) or CSV.

:func:`write_mcap` writes one MCAP channel per message of the database found in the
log (topic ``/can/NAME``, message encoding ``json``, a JSON Schema per message naming
each signal's unit and DBC comment: what Foxglove opens), each frame a JSON object of
every DBC signal's value at the frame's log time. :func:`write_csv` writes one CSV
per message into a folder (``NAME.csv``: ``time_s`` and one column per signal, the
unit in the header, ``Spool1 [%]``). Both write to a temporary name and rename when
complete (nothing partial is left); :func:`convert_log` picks one by ``to``.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from pathlib import Path

from ..errors import InputError
from .log import DecodedLog, MessageColumns, decode_log

__all__ = ["FORMATS", "convert_log", "message_schema", "write_csv", "write_mcap"]

FORMATS = ("mcap", "csv")


def message_schema(msg: MessageColumns) -> dict:
    """The JSON Schema of one message's JSON objects (each signal a number with its unit)."""
    props = {"time_s": {"type": "number", "description": "log time from the first frame, s"}}
    for name in msg.signals:
        unit = msg.units.get(name, "")
        text = msg.comments.get(name, "")
        props[name] = {"type": "number",
                       "description": f"{text} [{unit}]" if unit else text}
        if unit:
            props[name]["unit"] = unit
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": msg.name,
            "type": "object", "properties": props, "required": list(props)}


def write_mcap(log: DecodedLog, path: str | Path) -> Path:
    """Write ``log`` as an MCAP file at ``path`` (temporary file, then renamed)."""
    from mcap.writer import Writer

    out = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.tmp-", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            w = Writer(stream)
            w.start(profile="", library="quadcrawler")
            channels = {}
            for msg in log.messages.values():
                sid = w.register_schema(msg.name, "jsonschema",
                                        json.dumps(message_schema(msg)).encode())
                channels[msg.name] = w.register_channel(
                    f"/can/{msg.name}", "json", sid,
                    {"frame_id": f"0x{msg.frame_id:08X}"})
            seq = 0
            for name, row in log.order:
                msg = log.messages[name]
                t = float(msg.time[row])
                obj = {"time_s": t}
                obj.update({k: float(v[row]) for k, v in msg.signals.items()})
                stamp = int(round((log.t0 + t) * 1e9))
                w.add_message(channels[name], log_time=stamp, publish_time=stamp,
                              data=json.dumps(obj).encode(), sequence=seq)
                seq += 1
            w.finish()
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def write_csv(log: DecodedLog, folder: str | Path) -> Path:
    """Write one CSV per message of ``log`` into ``folder`` (created whole, or not at all)."""
    out = Path(folder)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        for msg in log.messages.values():
            names = list(msg.signals)
            header = ["time_s"] + [f"{n} [{msg.units[n]}]" if msg.units.get(n) else n
                                   for n in names]
            with open(tmp / f"{msg.name}.csv", "w", newline="", encoding="utf-8") as fh:
                wr = csv.writer(fh)
                wr.writerow(header)
                cols = [msg.time] + [msg.signals[n] for n in names]
                for i in range(msg.time.size):
                    wr.writerow([repr(float(c[i])) for c in cols])
        if out.exists():
            if not (out.is_dir() and all(p.suffix == ".csv" for p in out.iterdir())):
                raise InputError("exists and is not a folder of CSV files this command wrote",
                                 file=out)
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def convert_log(path: str | Path, to: str, out: str | Path, db=None) -> tuple[DecodedLog, Path]:
    """Decode the bus log ``path`` and write it as ``to`` (``"mcap"`` or ``"csv"``) at ``out``.

    Raises
    ------
    InputError
        A bad format name, a bad log (:func:`~quadcrawler.calibration.log.decode_log`), an
        output place that cannot be written; nothing is written then.
    """
    if to not in FORMATS:
        raise InputError(f"expected one of {', '.join(FORMATS)}", key="--to", value=to)
    target = Path(out)
    if not target.parent.is_dir():
        raise InputError("its folder does not exist", file=target)
    log = decode_log(path, db)
    try:
        written = write_mcap(log, target) if to == "mcap" else write_csv(log, target)
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror or exc}", file=target) from None
    return log, written
