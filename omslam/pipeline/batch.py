"""``omslam batch``: many ``omslam run`` jobs from a manifest, local workers, array-job shards, one summary.

Manifest: CSV with header ``name,data,stride,options`` (``options``: extra ``omslam run`` options),
or YAML with ``jobs:`` (a list of mappings with the same keys) and/or ``grid:`` (``data`` list plus
lists of settings, e.g. ``stride: [10, 20, 30]`` and ``matcher: [aliked, sift]``, expanded into
every combination). Each job runs in its own process into ``DIR/<name>/``.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from ..errors import ConfigError, OmslamError
from ..io import write_json, write_text
from .folder import is_complete

SUMMARY_COLUMNS = [
    "name",
    "status",
    "ate_rmse_m",
    "frames",
    "loop_closures",
    "seconds",
    "error",
    "data",
    "stride",
    "options",
    "setting",
]
GRID_OPTIONS = {
    "matcher": "--matcher",
    "max_keypoints": "--max-keypoints",
    "robust": "--robust",
    "preset": "--preset",
    "objects": "--objects",
}


@dataclass
class Job:
    name: str
    data: str
    stride: int | None = None
    options: str = ""
    setting: str = ""  # the grid setting this job belongs to (for the ablation table)

    def command(self, out: Path) -> list[str]:
        cmd = [sys.executable, "-m", "omslam", "run", self.data, "--out", str(out)]
        if self.stride is not None:
            cmd += ["--stride", str(self.stride)]
        return cmd + shlex.split(self.options)


def _job(d: dict, where: str, row: int) -> Job:
    missing = [k for k in ("name", "data") if not d.get(k)]
    if missing:
        raise OmslamError(where, f"job {row}: missing {', '.join(missing)}")
    name = str(d["name"])
    if "/" in name or name.startswith(".") or name in ("summary", ""):
        raise OmslamError(where, f"job {row}: name {name!r} cannot be a folder name")
    stride = d.get("stride")
    try:
        stride = None if stride in (None, "") else int(stride)
    except (TypeError, ValueError):
        raise OmslamError(where, f"job {row}: stride {stride!r} is not a whole number") from None
    return Job(name, str(d["data"]), stride, str(d.get("options") or ""), str(d.get("setting") or ""))


def expand_grid(grid: dict, where: str) -> list[Job]:
    data = grid.get("data")
    if not data:
        raise OmslamError(where, "grid needs a 'data' list")
    data = [data] if isinstance(data, str) else list(data)
    keys = [k for k in grid if k != "data"]
    for k in keys:
        if k != "stride" and k not in GRID_OPTIONS:
            raise OmslamError(where, f"grid key {k!r} unknown; use stride or {', '.join(GRID_OPTIONS)}")
    values = [v if isinstance(v, list) else [v] for v in (grid[k] for k in keys)]
    jobs = []
    for combo in itertools.product(*values):
        setting = " ".join(f"{k}={v}" for k, v in zip(keys, combo))
        opts = " ".join(f"{GRID_OPTIONS[k]} {shlex.quote(str(v))}" for k, v in zip(keys, combo) if k != "stride")
        stride = dict(zip(keys, combo)).get("stride")
        for d in data:
            tag = "-".join(f"{k}{v}" for k, v in zip(keys, combo))
            jobs.append(Job(f"{Path(d).name}-{tag}" if tag else Path(d).name, str(d), stride, opts, setting))
    return jobs


def read_manifest(path: Path) -> list[Job]:
    if not path.is_file():
        raise OmslamError(path, "manifest is missing")
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            doc = yaml.safe_load(text) or {}
        except yaml.YAMLError:
            raise OmslamError(path, "not valid YAML") from None
        if isinstance(doc, list):
            doc = {"jobs": doc}
        if not isinstance(doc, dict):
            raise OmslamError(path, "expected 'jobs:' and/or 'grid:'")
        jobs = [_job(d, str(path), k + 1) for k, d in enumerate(doc.get("jobs") or [])]
        if doc.get("grid"):
            jobs += expand_grid(doc["grid"], str(path))
    else:
        rows = list(csv.DictReader(io.StringIO(text)))
        if not rows or "name" not in rows[0] or "data" not in rows[0]:
            raise OmslamError(path, "CSV manifest needs a header 'name,data,stride,options' and at least one job")
        jobs = [_job(r, str(path), k + 1) for k, r in enumerate(rows)]
    if not jobs:
        raise OmslamError(path, "lists no jobs")
    names = [j.name for j in jobs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise OmslamError(path, f"job names must be unique: {', '.join(sorted(dup))}")
    return jobs


def shard_from_env(shard: str | None, shards: int | None) -> tuple[int, int]:
    """(index, count): from --shard I/N, else from the array-job variables of Kubernetes (Indexed
    Jobs: JOB_COMPLETION_INDEX, count from --shards), Slurm (SLURM_ARRAY_TASK_ID / _COUNT) or AWS
    Batch (AWS_BATCH_JOB_ARRAY_INDEX, count from --shards); else (0, 1)."""
    if shard:
        try:
            i, n = (int(v) for v in shard.split("/"))
        except ValueError:
            raise ConfigError("shard", "expected I/N, e.g. 0/4") from None
    elif "SLURM_ARRAY_TASK_ID" in os.environ:
        i = int(os.environ["SLURM_ARRAY_TASK_ID"]) - int(os.environ.get("SLURM_ARRAY_TASK_MIN", 0))
        n = int(os.environ.get("SLURM_ARRAY_TASK_COUNT", shards or 0))
    elif "JOB_COMPLETION_INDEX" in os.environ or "AWS_BATCH_JOB_ARRAY_INDEX" in os.environ:
        i = int(os.environ.get("JOB_COMPLETION_INDEX") or os.environ["AWS_BATCH_JOB_ARRAY_INDEX"])
        n = shards or 0
    else:
        return 0, 1
    if n < 1:
        raise ConfigError("shards", "the array job's index is set but not the number of shards: pass --shards N")
    if not 0 <= i < n:
        raise ConfigError("shard", f"index {i} is outside 0..{n - 1}")
    return i, n


def shard_jobs(jobs: list[Job], index: int, count: int) -> list[Job]:
    """Job k of the manifest belongs to shard k mod count: deterministic, each job exactly once."""
    return [j for k, j in enumerate(jobs) if k % count == index]


@dataclass
class JobResult:
    name: str
    status: str
    ate_rmse_m: float | None = None
    frames: int | None = None
    loop_closures: int | None = None
    seconds: float = 0.0
    error: str = ""
    data: str = ""
    stride: int | None = None
    options: str = ""
    setting: str = ""


def _from_report(job: Job, out: Path, status: str, seconds: float) -> JobResult:
    rep = json.loads((out / "report.json").read_text())
    s = rep.get("summary", {})
    return JobResult(
        job.name,
        status,
        s.get("ate_rmse_m"),
        s.get("frames"),
        s.get("loops_kept"),
        seconds if status == "ok" else float(s.get("timings", {}).get("total", 0.0)),
        "",
        job.data,
        job.stride,
        job.options,
        job.setting,
    )


def complete(job: Job, out: Path) -> bool:
    """Finished, by this job's own command: a rerun with other options or data is not skipped."""
    recorded = out / "job.json"
    try:
        same = recorded.is_file() and json.loads(recorded.read_text()).get("command") == job.command(out)[1:]
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        same = False
    return same and is_complete(out) and (out / "report.json").is_file()


def run_job(job: Job, root: Path) -> JobResult:
    out = root / job.name
    if complete(job, out):
        return _from_report(job, out, "skipped", 0.0)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "job.json", {"command": job.command(out)[1:]})
    t0 = time.perf_counter()
    with open(out / "omslam.log", "w") as log:
        cp = subprocess.run(job.command(out), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    if cp.returncode == 0 and complete(job, out):
        return _from_report(job, out, "ok", seconds)
    lines = [l.strip() for l in (out / "omslam.log").read_text(errors="replace").splitlines() if l.strip()]
    err = next((l for l in reversed(lines) if l.startswith("error:")), lines[-1] if lines else f"exit {cp.returncode}")
    return JobResult(
        job.name,
        "failed",
        None,
        None,
        None,
        seconds,
        err.removeprefix("error:").strip(),
        job.data,
        job.stride,
        job.options,
        job.setting,
    )


def run_batch(jobs: list[Job], root: Path, workers: int = 1, on_done=None) -> list[JobResult]:
    root.mkdir(parents=True, exist_ok=True)
    results: dict[str, JobResult] = {}
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for res in pool.map(lambda j: run_job(j, root), jobs):
            results[res.name] = res
            if on_done:
                on_done(res)
    return [results[j.name] for j in jobs]


def summary_csv(results: list[JobResult]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in results:
        d = asdict(r)
        d["ate_rmse_m"] = "" if r.ate_rmse_m is None else f"{r.ate_rmse_m:.6f}"
        d["seconds"] = f"{r.seconds:.1f}"
        w.writerow({k: ("" if d[k] is None else d[k]) for k in SUMMARY_COLUMNS})
    return buf.getvalue()


def read_summary(path: Path) -> list[JobResult]:
    out = []
    for r in csv.DictReader(path.open()):
        out.append(
            JobResult(
                r["name"],
                r["status"],
                float(r["ate_rmse_m"]) if r["ate_rmse_m"] else None,
                int(r["frames"]) if r["frames"] else None,
                int(r["loop_closures"]) if r["loop_closures"] else None,
                float(r["seconds"] or 0),
                r["error"],
                r["data"],
                int(r["stride"]) if r["stride"] else None,
                r["options"],
                r["setting"],
            )
        )
    return out


def summary_markdown(results: list[JobResult]) -> str:
    lines = [
        "# omslam batch summary",
        "",
        "| job | status | ATE rmse (cm) | frames | loop closures | time (s) | error |",
        "| --- | --- | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in results:
        ate = "" if r.ate_rmse_m is None else f"{r.ate_rmse_m * 100:.2f}"
        lines.append(
            f"| {r.name} | {r.status} | {ate} | {r.frames or ''} "
            f"| {r.loop_closures if r.loop_closures is not None else ''} "
            f"| {r.seconds:.1f} | {r.error} |"
        )
    settings = sorted({r.setting for r in results if r.setting})
    if settings:
        datas = sorted({Path(r.data).name for r in results if r.setting})
        lines += [
            "",
            "## ATE rmse (cm) per setting",
            "",
            "| setting | " + " | ".join(datas) + " | mean |",
            "| --- | " + " | ".join("---:" for _ in datas) + " | ---: |",
        ]
        for s in settings:
            cells, vals = [], []
            for d in datas:
                v = [
                    r.ate_rmse_m
                    for r in results
                    if r.setting == s and Path(r.data).name == d and r.ate_rmse_m is not None
                ]
                cells.append(f"{v[0] * 100:.2f}" if v else "failed")
                vals += v
            mean = f"{100 * sum(vals) / len(vals):.2f}" if vals and len(vals) == len(datas) else "n/a"
            lines.append(f"| {s} | " + " | ".join(cells) + f" | {mean} |")
    return "\n".join(lines) + "\n"


def write_summary(root: Path, results: list[JobResult], stem: str = "summary") -> None:
    write_text(root / f"{stem}.csv", summary_csv(results))
    write_text(root / f"{stem}.md", summary_markdown(results))


def merge(root: Path, jobs: list[Job] | None = None) -> list[JobResult]:
    """Combine the shards' summaries into DIR/summary.csv (in manifest order when jobs are given)."""
    parts = sorted(root.glob("summary-shard-*.csv"))
    if not parts:
        raise OmslamError(root, "no shard summaries (summary-shard-*.csv) to merge")
    by_name: dict[str, JobResult] = {}
    for p in parts:
        for r in read_summary(p):
            by_name[r.name] = r
    order = [j.name for j in jobs] if jobs else sorted(by_name)
    missing = [n for n in order if n not in by_name]
    if missing:
        raise OmslamError(root, f"shard summaries lack jobs: {', '.join(missing[:5])}")
    results = [by_name[n] for n in order]
    write_summary(root, results)
    return results
