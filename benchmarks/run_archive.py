"""Pack a ``benchmarks/scores.py`` run folder into one tar file that a later session unpacks and resumes from.

A run folder (``--work-dir/<task>/seed<k>``) holds every stage's evaluations (small ``results.json`` files, the
curves, the csv logs) and checkpoints of 18 MB each, one kept per scored chunk. The archive keeps what resuming
needs: every file under ``--small`` bytes, each stage's latest ``checkpoint.pt``, and the kept chunk each later stage
reads (the best-scored ``step<k>.pt`` of ``curve.json`` and of every ``distill_curve.json``). A kept chunk equal to
its stage's latest checkpoint is stored once (a hard link in the tar). The other kept chunks are left out: their
scores are in the curves, which is all :func:`scores.train_in_chunks` reads of a chunk already scored.

    python benchmarks/run_archive.py pack runs/long/hopper-medium-expert/seed1 runs/seed1.tar
    python benchmarks/run_archive.py unpack runs/seed1.tar /elsewhere/long/hopper-medium-expert/seed1
"""

from __future__ import annotations

import argparse
import filecmp
import json
import shutil
import tarfile
import tempfile
from pathlib import Path


def best_chunk(curve_file: Path) -> Path | None:
    """The kept checkpoint of the best-scored point of a curve file (``step<k>.pt`` in the stage's folder), if any."""
    points = [p for p in json.loads(curve_file.read_text()) if "normalized_score_mean" in p]
    if not points:
        return None
    stage = "teacher" if curve_file.name == "curve.json" else "distill"
    best = max(points, key=lambda p: p["normalized_score_mean"])
    return curve_file.parent / stage / f"step{best['step']}.pt"


def archive_members(run: Path, small: int = 1 << 20) -> list[Path]:
    """The files of ``run`` that :func:`pack` keeps (see the module's docstring), sorted."""
    keep = {p for p in run.rglob("*") if p.is_file() and (p.stat().st_size < small or p.name == "checkpoint.pt")}
    for curve in [run / "curve.json", *run.rglob("distill_curve.json")]:
        kept = best_chunk(curve) if curve.is_file() else None
        if kept is not None and kept.is_file():
            keep.add(kept)
    return sorted(keep)


def pack(run: Path, archive: Path, small: int = 1 << 20) -> list[str]:
    """Write ``archive`` (a tar, through a temporary file) from the run folder ``run``; returns the member names."""
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"pack: the run folder {run} does not exist")
    members = archive_members(run, small)
    archive.parent.mkdir(parents=True, exist_ok=True)
    tmp = archive.with_name(f".{archive.name}.tmp")
    with tarfile.open(tmp, "w") as tar:
        for path in members:
            name = path.relative_to(run).as_posix()
            latest = path.with_name("checkpoint.pt")
            if path.name != "checkpoint.pt" and latest in members and filecmp.cmp(path, latest, shallow=False):
                info = tar.gettarinfo(str(path), name)
                info.type, info.linkname, info.size = tarfile.LNKTYPE, latest.relative_to(run).as_posix(), 0
                tar.addfile(info)
            else:
                tar.add(str(path), name)
    tmp.replace(archive)
    return [p.relative_to(run).as_posix() for p in members]


def unpack(archive: Path, run: Path) -> None:
    """Extract ``archive`` into the run folder ``run``, which must not exist yet or be empty (nothing is
    overwritten); extracted beside it first and renamed into place."""
    run = Path(run)
    if run.exists() and any(run.iterdir()):
        raise FileExistsError(f"unpack: {run} is not empty; unpack into a new folder (nothing there is overwritten)")
    run.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{run.name}-", dir=run.parent))
    try:
        with tarfile.open(archive) as tar:
            if hasattr(tarfile, "data_filter"):  # Python >= 3.10.12 / 3.11.4: no paths outside ``staging``
                tar.extractall(staging, filter="data")
            else:
                tar.extractall(staging)
        if run.exists():
            run.rmdir()
        staging.replace(run)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pack", help="run folder -> archive")
    p.add_argument("run")
    p.add_argument("archive")
    p.add_argument("--small", type=int, default=1 << 20, help="files under this many bytes are all kept")
    u = sub.add_parser("unpack", help="archive -> a new run folder")
    u.add_argument("archive")
    u.add_argument("run")
    args = parser.parse_args(argv)
    if args.command == "pack":
        names = pack(Path(args.run), Path(args.archive), args.small)
        size = Path(args.archive).stat().st_size
        print(f"{args.archive}: {len(names)} files, {size / 2**20:.1f} MiB")
    else:
        unpack(Path(args.archive), Path(args.run))
        print(f"{args.run}: unpacked from {args.archive}")


if __name__ == "__main__":
    main()
