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
import re
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import yaml

from ..errors import ConfigError, InputError, OmslamError
from ..io import read_yaml, write_json, write_text
from .folder import is_complete

SUMMARY_COLUMNS = [
    "name",
    "status",
    "ate_rmse_m",
    "frames",
    "registered",
    "segments",
    "loop_closures",
    "seconds",
    "error",
    "data",
    "stride",
    "options",
    "setting",
]
# What batch wrote before "registered" and "segments" (an ATE says nothing without the keyframes it
# covers): its summaries are still batch's own, to overwrite and to merge.
EARLIER_COLUMNS = [c for c in SUMMARY_COLUMNS if c not in ("registered", "segments")]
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
    problem: str = ""  # why the manifest row cannot run: the job is reported failed, the others run

    def command(self, out: Path) -> list[str]:
        cmd = [sys.executable, "-m", "omslam", "run", self.data, "--out", str(out)]
        if self.stride is not None:
            cmd += ["--stride", str(self.stride)]
        return cmd + shlex.split(self.options)


# Names that are batch's own files in DIR (a job folder there would clash with them).
RESERVED = re.compile(r"summary(\.csv|\.md|-shard-.*)?", re.IGNORECASE)


def _name_problem(name: str) -> str:
    if not name or name in (".", "..") or name.startswith("."):
        return f"name {name!r} cannot be a folder name (empty or starting with a dot)"
    if any(c in name for c in "/\\\0"):
        return f"name {name!r} cannot be a folder name (it holds a path separator)"
    if RESERVED.fullmatch(name):
        return f"name {name!r} is taken by batch's summary files"
    return ""


def _job(d: object, row: int) -> Job:
    """One manifest row as a job; a row that cannot run becomes a job with its ``problem``."""
    if not isinstance(d, dict):
        return Job(f"row-{row}", "", problem=f"job {row}: expected a mapping of name, data, stride, options")
    name = str(d.get("name") or "").strip() or f"row-{row}"
    data, options, setting = (str(d.get(k) or "") for k in ("data", "options", "setting"))

    def bad(problem: str, stride: int | None = None) -> Job:
        return Job(name, data, stride, options, setting, problem=f"job {row}: {problem}")

    missing = [k for k in ("name", "data") if not d.get(k)]
    if missing:
        return bad(f"missing {', '.join(missing)}")
    if problem := _name_problem(name):
        return bad(problem)
    try:
        stride = None if d.get("stride") in (None, "") else int(d["stride"])
    except (TypeError, ValueError):
        return bad(f"stride {d.get('stride')!r} is not a whole number")
    try:
        shlex.split(options)
    except ValueError as e:
        return bad(f"options cannot be parsed ({e})", stride)
    return Job(name, data, stride, options, setting)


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
    """The manifest's jobs in order. A malformed manifest is an error; a bad row is a job whose
    ``problem`` says why, so that the other jobs still run and the summary lists it as failed."""
    if not path.is_file():
        raise OmslamError(path, "manifest is missing")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise OmslamError(path, "not a text file (expected UTF-8 CSV or YAML)") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            doc = read_yaml(text) or {}
        except yaml.YAMLError:
            raise OmslamError(path, "not valid YAML") from None
        if isinstance(doc, list):
            doc = {"jobs": doc}
        if not isinstance(doc, dict):
            raise OmslamError(path, "expected 'jobs:' and/or 'grid:'")
        listed = doc.get("jobs") or []
        if not isinstance(listed, list):
            raise OmslamError(path, f"'jobs:' must be a list of jobs, got a {type(listed).__name__}")
        if not isinstance(doc.get("grid") or {}, dict):
            raise OmslamError(path, "'grid:' must be a mapping of data and settings")
        jobs = [_job(d, k + 1) for k, d in enumerate(listed)]
        if doc.get("grid"):
            jobs += expand_grid(doc["grid"], str(path))
    else:
        try:
            rows = list(csv.DictReader(io.StringIO(text)))
        except csv.Error as e:
            raise OmslamError(path, f"not valid CSV ({e})") from None
        if not rows or "name" not in rows[0] or "data" not in rows[0]:
            raise OmslamError(path, "CSV manifest needs a header 'name,data,stride,options' and at least one job")
        jobs = [_job(r, k + 1) for k, r in enumerate(rows)]
    if not jobs:
        raise OmslamError(path, "lists no jobs")
    first: dict[str, int] = {}
    for k, job in enumerate(jobs):
        if job.problem:
            continue
        if job.name in first:
            # Renamed so that the summary (and a merge of shards) keeps one row per manifest row.
            problem = f"job {k + 1}: name {job.name!r} is already job {first[job.name] + 1}'s"
            jobs[k] = replace(job, name=f"row-{k + 1}", problem=problem)
        else:
            first[job.name] = k
    return jobs


def _index(variable: str) -> int:
    value = os.environ[variable]
    try:
        return int(value)
    except ValueError:
        raise OmslamError(variable, f"is {value!r} in the environment, not a whole number") from None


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
        i = _index("SLURM_ARRAY_TASK_ID") - (
            _index("SLURM_ARRAY_TASK_MIN") if "SLURM_ARRAY_TASK_MIN" in os.environ else 0
        )
        n = _index("SLURM_ARRAY_TASK_COUNT") if "SLURM_ARRAY_TASK_COUNT" in os.environ else (shards or 0)
    elif "JOB_COMPLETION_INDEX" in os.environ or "AWS_BATCH_JOB_ARRAY_INDEX" in os.environ:
        i = _index("JOB_COMPLETION_INDEX" if "JOB_COMPLETION_INDEX" in os.environ else "AWS_BATCH_JOB_ARRAY_INDEX")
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
    registered: int | None = None  # keyframes in the trajectory (the ATE's coverage)
    segments: int | None = None  # chains kept apart from it (segments/)


def _report_summary(out: Path) -> dict | None:
    """The summary in ``out/report.json``, or None where it is missing or not a report."""
    try:
        rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):  # missing, unreadable, not UTF-8 or not JSON
        return None
    s = rep.get("summary") if isinstance(rep, dict) else None
    return s if isinstance(s, dict) else None


def _float(s: dict, key: str) -> float | None:
    v = s.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _int(s: dict, key: str) -> int | None:
    v = _float(s, key)
    return None if v is None else int(v)


def _from_report(job: Job, s: dict, status: str, seconds: float) -> JobResult:
    timings = s.get("timings")
    recorded = _float(timings, "total") if isinstance(timings, dict) else None
    return JobResult(
        job.name,
        status,
        _float(s, "ate_rmse_m"),
        _int(s, "frames"),
        _int(s, "loops_kept"),
        seconds if status == "ok" else (recorded or 0.0),
        "",
        job.data,
        job.stride,
        job.options,
        job.setting,
        registered=_int(s, "registered"),
        segments=len(s["segments"]) if isinstance(s.get("segments"), list) else None,
    )


def _failed(job: Job, seconds: float, error: str) -> JobResult:
    return JobResult(
        job.name, "failed", None, None, None, seconds, error, job.data, job.stride, job.options, job.setting
    )


def complete(job: Job, out: Path) -> dict | None:
    """The report's summary if the job finished by this job's own command (a rerun with other
    options or data is not skipped) and left a readable report; else None."""
    recorded = out / "job.json"
    try:
        same = recorded.is_file() and json.loads(recorded.read_text()).get("command") == job.command(out)[1:]
    except (ValueError, AttributeError):  # not JSON, not UTF-8, not a mapping
        same = False
    return _report_summary(out) if same and is_complete(out) else None


# The thread pools of a job's process that do not see the others: torch's and Open3D's OpenMP,
# and OpenCV's own.
THREAD_SETTINGS = ("OMP_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")


def job_environment(workers: int, environ: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of each job's process: with ``workers`` jobs at once, each job's thread
    pools get their share of the cores, where the user has not set them. Each process took every
    core for itself: two fr1_desk9 runs at once on 2 cores took 15.9 s, 9.6 s on a thread each."""
    env = dict(os.environ if environ is None else environ)
    if workers > 1:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        for name in THREAD_SETTINGS:
            env.setdefault(name, str(max(1, cores // workers)))
    return env


def run_job(job: Job, root: Path, env: dict[str, str] | None = None) -> JobResult:
    """``job`` run in its own process into ``root/<name>`` (``env``: that process's environment,
    this one's if None), or skipped where it finished before, or failed where it cannot run."""
    if job.problem:
        return _failed(job, 0.0, job.problem)
    out = root / job.name
    if (done := complete(job, out)) is not None:
        return _from_report(job, done, "skipped", 0.0)
    if not Path(job.data).exists():  # what `omslam run` would say, without starting a process for it
        where = "" if Path(job.data).is_absolute() else f" (a relative path is taken from {os.getcwd()})"
        return _failed(job, 0.0, f"{job.data}: does not exist{where}")
    t0 = time.perf_counter()
    recorded = out / "job.json"
    try:
        out.mkdir(parents=True, exist_ok=True)
        # The command is recorded once it has finished: a rerun that fails before it touches the
        # folder (the row's new data does not exist) leaves the previous row's complete results
        # there, and they must not pass for this row's the next time.
        recorded.unlink(missing_ok=True)
        with open(out / "omslam.log", "w") as log:
            cp = subprocess.run(
                job.command(out), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
            )
        if cp.returncode == 0 and is_complete(out):
            write_json(recorded, {"command": job.command(out)[1:]})
    except (OSError, OmslamError) as e:  # e.g. DIR/<name> is a file: this job fails, the others run
        return _failed(job, time.perf_counter() - t0, f"{out}: cannot use as the job's folder ({e})")
    seconds = time.perf_counter() - t0
    if cp.returncode == 0 and (done := complete(job, out)) is not None:
        return _from_report(job, done, "ok", seconds)
    lines = [l.strip() for l in (out / "omslam.log").read_text(errors="replace").splitlines() if l.strip()]
    err = next((l for l in reversed(lines) if l.startswith("error:")), lines[-1] if lines else f"exit {cp.returncode}")
    return _failed(job, seconds, err.removeprefix("error:").strip())


def run_batch(jobs: list[Job], root: Path, workers: int = 1, on_done=None) -> list[JobResult]:
    root.mkdir(parents=True, exist_ok=True)
    results: dict[str, JobResult] = {}
    env = job_environment(workers)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for res in pool.map(lambda j: run_job(j, root, env), jobs):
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
    def number(v: str, kind: type):
        return kind(v) if v else None

    out = []
    try:
        for r in csv.DictReader(path.open(encoding="utf-8")):
            out.append(
                JobResult(
                    r["name"],
                    r["status"],
                    number(r["ate_rmse_m"], float),
                    number(r["frames"], int),
                    number(r["loop_closures"], int),
                    float(r["seconds"] or 0),
                    r["error"],
                    r["data"],
                    number(r["stride"], int),
                    r["options"],
                    r["setting"],
                    registered=number(r.get("registered") or "", int),
                    segments=number(r.get("segments") or "", int),
                )
            )
    except (KeyError, TypeError, ValueError, csv.Error) as e:
        raise OmslamError(path, f"not a batch summary ({type(e).__name__}: {e}); rerun that shard") from None
    return out


def _coverage(r: JobResult) -> str:
    """ " (14 of 30)" where the ATE covers only some keyframes: settings that register fewer are
    not compared as if they had all."""
    if r.registered is None or r.frames is None or r.registered == r.frames:
        return ""
    return f" ({r.registered} of {r.frames})"


def job_line(r: JobResult) -> str:
    """The line ``omslam batch`` prints as a job ends: its status and name, then the error, or the
    ATE and how many keyframes it covers where that is not all of them. A run that registered 1 of
    its 2 keyframes read "ok  cab", as if nothing were amiss."""
    head = f"{r.status:8s} {r.name}"
    if r.error:
        return f"{head}: {r.error}"
    if r.ate_rmse_m is not None:
        return f"{head}  ATE {r.ate_rmse_m * 100:.2f} cm{_coverage(r)}"
    if _coverage(r):
        return f"{head}  {r.registered} of {r.frames} keyframes registered"
    return head


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def summary_markdown(results: list[JobResult]) -> str:
    lines = [
        "# omslam batch summary",
        "",
        "| job | status | ATE rmse (cm) | frames | registered | segments | loop closures | time (s) | error |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in results:
        ate = "" if r.ate_rmse_m is None else f"{r.ate_rmse_m * 100:.2f}"
        lines.append(
            f"| {_cell(r.name)} | {r.status} | {ate} | {r.frames or ''} "
            f"| {'' if r.registered is None else r.registered} | {'' if r.segments is None else r.segments} "
            f"| {r.loop_closures if r.loop_closures is not None else ''} "
            f"| {r.seconds:.1f} | {_cell(r.error)} |"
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
                done = [r for r in results if r.setting == s and Path(r.data).name == d and r.ate_rmse_m is not None]
                vals += [r.ate_rmse_m for r in done if r.ate_rmse_m is not None]
                first = done[0].ate_rmse_m if done else None  # the cell and its coverage: one job's
                cells.append("failed" if first is None else f"{first * 100:.2f}{_coverage(done[0])}")
            mean = f"{100 * sum(vals) / len(vals):.2f}" if vals and len(vals) == len(datas) else "n/a"
            lines.append(f"| {s} | " + " | ".join(cells) + f" | {mean} |")
    return "\n".join(lines) + "\n"


def check_summary_is_ours(root: Path, stem: str = "summary") -> None:
    """Raise where DIR/<stem>.csv or .md exists and is not a batch summary (its first line): the
    summary would overwrite it (a user's own summary.csv in --out was). Checked before any job runs."""
    firsts = {
        f"{stem}.csv": {",".join(SUMMARY_COLUMNS), ",".join(EARLIER_COLUMNS)},
        f"{stem}.md": {summary_markdown([]).splitlines()[0]},
    }
    for name, first in firsts.items():
        path = root / name
        if path.exists():
            try:
                with path.open(encoding="utf-8") as fh:
                    ours = fh.readline().rstrip("\r\n") in first
            except (OSError, UnicodeDecodeError):
                ours = False
            if not ours:
                raise InputError(path, "is not a batch summary, and the batch would overwrite it; choose another --out")


def write_summary(root: Path, results: list[JobResult], stem: str = "summary") -> None:
    write_text(root / f"{stem}.csv", summary_csv(results))
    write_text(root / f"{stem}.md", summary_markdown(results))


def merge(root: Path, jobs: list[Job] | None = None) -> list[JobResult]:
    """Combine the shards' summaries into DIR/summary.csv (in manifest order when jobs are given).
    A job's row is the newest shard's; with ``jobs``, only rows of the job's own data, stride and
    options count: shard summaries of an earlier manifest (another shard count leaves other files)
    are not merged as this one's."""
    check_summary_is_ours(root)
    # Oldest first, so that a newer shard's row replaces an older one's.
    parts = sorted(root.glob("summary-shard-*.csv"), key=lambda p: (p.stat().st_mtime_ns, p.name))
    if not parts:
        raise OmslamError(root, "no shard summaries (summary-shard-*.csv) to merge")
    wanted = {j.name: (j.data, j.stride, j.options, j.setting) for j in jobs or []}
    by_name: dict[str, JobResult] = {}
    for p in parts:
        for r in read_summary(p):
            if not wanted or wanted.get(r.name) == (r.data, r.stride, r.options, r.setting):
                by_name[r.name] = r
    order = list(wanted) if wanted else sorted(by_name)
    missing = [n for n in order if n not in by_name]
    if missing:
        raise OmslamError(
            root, f"shard summaries lack jobs (or hold them as another manifest had them): {', '.join(missing[:5])}"
        )
    results = [by_name[n] for n in order]
    write_summary(root, results)
    return results
