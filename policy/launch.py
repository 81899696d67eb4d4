"""`train-policy --nproc N`: N local processes of one data-parallel run (`policy.distributed`), and the one line
a user reads when one of them fails.

`launch` writes the job (config and paths) to a temporary directory and starts N workers (`python -m
policy.launch JOB`) with torchrun's environment contract (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR 127.0.0.1,
MASTER_PORT a free port) and one torch thread each unless OMP_NUM_THREADS (or the config's `threads`) says
otherwise. Rank 0 keeps the terminal (progress bar, log lines, the summary); every other rank writes to a log
file in that directory, which is deleted after a clean run and kept (and named) after a crash.

When a rank fails, the others stop: a surviving rank's next collective fails at once (the dead rank's sockets
close), it exits with `PEER_LOST` and prints nothing, and the launcher stops any rank still running. The user
reads one line naming the rank that failed first and how, e.g.
`error: rank 1 of 2 exited (signal 9, SIGKILL); the run in runs/x can continue with --resume`, and the exit code is
1 (2 when the failure was a bad input, whose own `error:` line is the one printed).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.common.config import to_dict
from pipeline.common.errors import InputError
from policy.config import TrainConfig, saved_train_config

PEER_LOST = 3  # exit code of a rank that stopped because another one failed (the launcher names that one)
POLL_S = 0.05
GRACE_S = 10.0  # how long the launcher lets ranks end on their own once one has failed, before SIGTERM
BAD_INPUT = 2  # `pipeline.common.errors.command_boundary`'s exit code


@dataclass(frozen=True)
class TrainJob:
    """One `train-policy` call: `policy.train.train_policy`'s arguments."""

    cfg: TrainConfig
    store: Path
    data_dir: Path
    out: Path
    resume: bool = False
    images: str = "demo"
    backbone_path: Path | None = None

    def to_json(self) -> dict:
        paths = {k: str(getattr(self, k)) for k in ("store", "data_dir", "out")}
        backbone = None if self.backbone_path is None else str(self.backbone_path)
        return {"train": to_dict(self.cfg), **paths, "resume": self.resume, "images": self.images, "backbone": backbone}

    @staticmethod
    def from_json(raw: dict, source: Path) -> TrainJob:
        backbone = raw["backbone"] and Path(raw["backbone"])
        paths = (Path(raw["store"]), Path(raw["data_dir"]), Path(raw["out"]))
        return TrainJob(saved_train_config(raw["train"], source), *paths, raw["resume"], raw["images"], backbone)


def check_nproc(nproc: int, cfg: TrainConfig) -> None:
    """Refuse, before any process starts, a count that cannot split the run's batches."""
    if isinstance(nproc, bool) or not isinstance(nproc, int) or nproc < 1:
        raise InputError("--nproc", f"expected a positive int, got {nproc!r}")
    if nproc > cfg.batch_size:  # a rank without episodes would have no loss to backward
        raise InputError("--nproc", f"{nproc} processes need batch_size >= {nproc}, got batch_size={cfg.batch_size}")
    if nproc > 1 and os.environ.get("WORLD_SIZE", "") not in ("", "1"):
        raise InputError("--nproc", "this process is already one rank of a torchrun run; give one or the other")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _how(code: int) -> str:
    if code < 0:
        try:
            return f"signal {-code}, {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


def _last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:300] if lines else ""


def launch(job: TrainJob, nproc: int) -> int:
    """Run `job` on `nproc` local ranks; the exit code (0, 1 = a rank failed, 2 = bad input, 130 = interrupted).
    Prints at most one line of its own on stderr (see the module docstring)."""
    check_nproc(nproc, job.cfg)
    tmp = Path(tempfile.mkdtemp(prefix="navgpt2-ranks-"))
    spec = tmp / "job.json"
    spec.write_text(json.dumps(job.to_json()))
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()), "WORLD_SIZE": str(nproc)}
    env.setdefault("OMP_NUM_THREADS", "1")
    procs: list[subprocess.Popen] = []
    logs = [tmp / f"rank{r}.log" for r in range(nproc)]
    try:
        for r in range(nproc):
            out = None if r == 0 else open(logs[r], "wb")  # noqa: SIM115 (the child holds it; closed below)
            rank_env = {**env, "RANK": str(r), "LOCAL_RANK": str(r)}
            cmd = [sys.executable, "-m", "policy.launch", str(spec)]
            procs.append(subprocess.Popen(cmd, env=rank_env, stdout=out, stderr=subprocess.STDOUT if out else None))
            if out is not None:
                out.close()
        code, line = _watch(procs, logs, job.out)
    except KeyboardInterrupt:
        code, line = 130, f"error: interrupted; the run in {job.out} can continue with --resume"
    finally:
        _stop(procs)
    if line:
        print(line, file=sys.stderr)
    if code in (0, BAD_INPUT):
        shutil.rmtree(tmp, ignore_errors=True)
    return code


def _watch(procs: list[subprocess.Popen], logs: list[Path], out: Path) -> tuple[int, str]:
    """Wait until every rank has ended or one has failed; (exit code, the line to print or "")."""
    n = len(procs)
    resume = f"the run in {out} can continue with --resume"
    lost_since = None
    while True:
        codes = [p.poll() for p in procs]
        failed = [r for r, c in enumerate(codes) if c not in (None, 0, PEER_LOST)]
        if failed:
            r = failed[0]
            if codes[r] == BAD_INPUT:
                if r != 0 and _wait_for(procs[0], GRACE_S) == BAD_INPUT:
                    return BAD_INPUT, ""  # rank 0 printed the same refusal on the terminal
                return BAD_INPUT, "" if r == 0 else _last_line(logs[r])
            where = "" if r == 0 or codes[r] < 0 else f"; its log: {logs[r]} ({_last_line(logs[r])})"
            return 1, f"error: rank {r} of {n} exited ({_how(codes[r])}){where}; {resume}"
        if all(c is not None for c in codes):
            if all(c == 0 for c in codes):
                return 0, ""
            return 1, f"error: rank {codes.index(PEER_LOST)} of {n} lost the other ranks; {resume}"
        if PEER_LOST in codes:  # a rank saw a failure: the failed one should exit within moments
            lost_since = lost_since or time.monotonic()
            if time.monotonic() - lost_since > GRACE_S:
                alive = [r for r, c in enumerate(codes) if c is None]
                return 1, f"error: rank {alive[0]} of {n} stopped answering the others; {resume}"
        time.sleep(POLL_S)


def _wait_for(proc: subprocess.Popen, seconds: float) -> int | None:
    try:
        return proc.wait(seconds)
    except subprocess.TimeoutExpired:
        return None


def _stop(procs: list[subprocess.Popen]) -> None:
    """Every rank still running: given GRACE_S to end (its next collective fails), then SIGTERM, then SIGKILL."""
    deadline = time.monotonic() + GRACE_S
    for p in procs:
        _wait_for(p, max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        if _wait_for(p, 5.0) is None:
            p.kill()
            p.wait()


def _worker(spec: Path) -> int:
    """One rank: `train_policy` on the job in `spec`; rank 0 prints the summary. A bad input is its one `error:`
    line and exit code 2; a lost peer is exit code `PEER_LOST`, silently (the launcher names the failed rank)."""
    import logging

    from pipeline.common import numerics
    from pipeline.common.errors import error_line

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        numerics.apply()  # before anything loads torch
        job = TrainJob.from_json(json.loads(spec.read_text()), spec)
        from policy.distributed import RankLost
        from policy.train import train_policy

        try:
            summary = train_policy(
                job.cfg, job.store, job.data_dir, job.out, job.resume, True, job.images, job.backbone_path
            )
        except RankLost:
            return PEER_LOST
    except (InputError, OSError) as e:
        print(f"error: {error_line(e)}", file=sys.stderr)
        return BAD_INPUT
    if os.environ.get("RANK", "0") == "0":
        print(summary.table())
    return 0


if __name__ == "__main__":
    raise SystemExit(_worker(Path(sys.argv[1])))
