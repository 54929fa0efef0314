"""``signalfree recover LOG -o FIXED [--overwrite]``: a log's complete part as a valid file.

A log whose writer was killed has no summary or footer, and the plain mcap reader rejects
it. This rewrites every message of every complete chunk, in log-time order, and every
metadata record that survived into ``FIXED``, a valid indexed MCAP file with a ``recovered``
record added (:func:`signalfree.launch.recording.recover`). It prints what was kept:
messages, topics, metadata records, complete and corrupt chunks, bytes read of the total.

A log that is not truncated is rewritten all the same (same messages, same metadata, plus the
``recovered`` record), and the command says it was not truncated. ``FIXED`` appears
atomically; an existing ``FIXED`` (``LOG`` itself included) is replaced only with
``--overwrite``.

A split set (``LOG`` its first part or its folder, ``docs/logs.md``) is merged into one
unsplit ``FIXED`` (its ``part`` records dropped; ``recovered`` says how many parts, and which
were missing); ``FIXED`` may then not be one of its parts. A later part given alone is
recovered alone, and in place (``-o LOG --overwrite``) it stays a part of its set.

Exit codes: 0 written (truncated or not); 2 a missing or non-MCAP ``LOG``, an existing
``FIXED`` without ``--overwrite``, an output directory that does not exist, ``FIXED`` a part
of the split set being merged.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP log, typically truncated")
    parser.add_argument("-o", "--out", metavar="FIXED", required=True,
                        help="where to write the valid log")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace FIXED if it exists (FIXED may be LOG itself)")


def command(args: argparse.Namespace) -> int:
    from signalfree.common.errors import ConfigError, LogError
    from signalfree.launch.recording import part_path, recover

    src, dst = Path(args.log), Path(args.out)
    if not src.exists() and not part_path(src, 1).exists():
        raise ConfigError(f"{src}: no such file")
    if dst.is_dir():
        raise ConfigError(f"{dst} is a directory")
    if not dst.parent.exists():
        raise ConfigError(f"cannot write {dst}: no directory {dst.parent}")
    if dst.exists() and not args.overwrite:
        raise ConfigError(f"{dst} exists; use --overwrite to replace it")
    try:
        stats = recover(src, dst)
    except OSError as exc:
        raise LogError(f"cannot write {dst}: {exc}") from exc
    if stats.truncated:
        print(f"{src} was truncated: kept {stats.messages} message(s) on {stats.topics} "
              f"topic(s) and {stats.metadata} metadata record(s) from {stats.chunks} complete "
              f"chunk(s); read {stats.bytes_read} of {stats.bytes_total} bytes")
        if stats.corrupt_chunks:
            print(f"skipped {stats.corrupt_chunks} corrupt chunk(s)")
    else:
        print(f"{src} was not truncated: rewrote all {stats.messages} message(s) on "
              f"{stats.topics} topic(s) and {stats.metadata} metadata record(s) "
              f"({stats.bytes_total} bytes)")
    print(f"wrote {dst}")
    return 0
