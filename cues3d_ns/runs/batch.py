"""``cues3d batch``: many scenes, one Ray task each, from a scene list to the per-scene tables.

    cues3d batch --scenes LIST --output DIR [--method cues3d] [--address ADDR] [--gpus-per-scene 1]
                 [--cpus-per-scene N] [--max-retries K] [--eval-args='...'] [-- extra ns-train args]

Scheduling, resources, retries and cancellation are Ray's (``ray.remote`` tasks with ``num_gpus`` / ``num_cpus``
requests, ``max_retries``, ``ray.cancel``); nothing here schedules. The same command runs on one machine (the
default ``--address local`` starts a private Ray instance here and stops it at the end) and on a cluster
(``--address auto`` on a node of a running Ray cluster, ``ray://HEAD:10001`` from outside; Ray on Slurm or
Kubernetes is a Ray cluster like any other, ``docs/batch.md``).

Each task works on one scene and writes only under ``DIR/<scene>/``:

1. ``DATASET:SRC`` lines only: ``cues3d convert DATASET`` into ``DIR/<scene>/data`` and ``cues3d masks import``
   (or ``cues3d masks sam``) there; prepared scene folders are read where they are and never written to.
2. ``ns-train METHOD`` in a subprocess (nerfstudio runs unmodified), run folder ``DIR/<scene>/METHOD/run``; a
   checkpoint left there by an interrupted attempt is resumed (``--load-dir``).
3. ``cues3d vote`` when the scene has 2D semantic maps and the run has no votes yet (training votes by itself
   after its last step; this covers a run resumed after that point).
4. ``cues3d eval`` when the scene has GT (``SCENE/gt``): ``DIR/<scene>/METHOD/run/eval.json``.

Everything each step prints goes to ``DIR/<scene>/batch.log``. A scene whose ``eval.json`` exists is skipped, so
running the command again resumes a batch; a failed scene is reported with its log and the line that names the
problem, and does not stop the others. Tasks report their stage (and ns-train's step) to a small Ray actor that
the driver reads for its live table. At the end ``cues3d eval-summary`` over every scene's ``eval.json`` writes
``DIR/summary.md`` and ``DIR/summary.csv``, and ``DIR/batch.json`` records each scene's state, times and log.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from cues3d_ns.io import layout, safe_io
from cues3d_ns.runs.eval_summary import EVAL_JSON, SUMMARY_MD

LOG_FILE = "batch.log"
"""Per scene, DIR/<scene>/batch.log: the output of every command the task ran for the scene."""
DONE_FILE = "done.json"
"""Per scene: stage times of the attempt that finished (what benchmarks/batch.py reads)."""
BATCH_FILE = "batch.json"
"""DIR/batch.json: the state of every scene of the last invocation."""
PREPARED_FILE = "prepared.json"
"""DIR/<scene>/prepared.json: convert + masks finished for a DATASET:SRC scene (not redone on a re-run)."""
DATA_DIR = "data"
RUN_TIMESTAMP = "run"
# Written by cues3d_ns.method.voting.save_vote_result; its presence means the run has semantic votes.
VOTES_FILE = layout.INSTANCE_CLASSES_FILE
DATASETS = ("scannet", "replica", "scannetpp")
MASK_FORMATS = ("cropformer", "sam", "png")
LINE_OPTIONS = ("name", "gt", "masks", "sam_checkpoint", "convert", "masks_args")
RESERVED_NAMES = {SUMMARY_MD, SUMMARY_MD.replace(".md", ".csv"), BATCH_FILE}

QUEUED, STARTING, CONVERTING, TRAINING = "queued", "starting", "converting", "training"
VOTING, EVALUATING = "voting", "evaluating"
DONE, FAILED, SKIPPED, CANCELLED = "done", "failed", "skipped", "cancelled"

_STEP_RE = re.compile(r"(?<![\d.])(\d+) \((\d{1,3}\.\d\d)%\)")  # nerfstudio LocalWriter: "1230 (41.00%)  ..."
_ANSI_RE = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


class BatchError(ValueError):
    """Bad batch input (scene list, options); the message names the file and line."""


class SceneFailed(RuntimeError):
    """A step of one scene failed in a way a retry may fix (crash, out of memory, node lost). Ray retries it."""


class SceneInputError(RuntimeError):
    """A step of one scene failed on its input (a bad mask file, missing data): retrying cannot help."""


# ------------------------------------------------------------------------------------------------ scene list
@dataclass
class SceneSpec:
    """One line of the scene list, paths absolute (the tasks may run on other machines)."""

    name: str
    where: str  # LIST:LINE, for messages
    data: Path  # the scene folder ns-train reads (DIR/<scene>/data for DATASET:SRC lines)
    gt: Optional[Path]
    dataset: Optional[str] = None
    src: Optional[Path] = None
    masks_format: Optional[str] = None
    masks_src: Optional[Path] = None
    sam_checkpoint: Optional[Path] = None
    convert_args: List[str] = field(default_factory=list)
    masks_args: List[str] = field(default_factory=list)


def parse_scene_list(path: Path, output: Path) -> List[SceneSpec]:
    """Read LIST (format in docs/batch.md). Relative paths are relative to the list file's folder."""
    path = Path(path)
    if not path.is_file():
        raise BatchError(f"{path}: scene list not found")
    base = path.resolve().parent
    output = Path(output).resolve()

    def resolve(p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else (base / q).resolve()

    specs: List[SceneSpec] = []
    seen: Dict[str, str] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        where = f"{path}:{lineno}"
        try:
            tokens = shlex.split(raw, comments=True)
        except ValueError as err:
            raise BatchError(f"{where}: cannot parse ({err})") from err
        if not tokens:
            continue
        head, opts = tokens[0], {}
        for tok in tokens[1:]:
            key, eq, value = tok.partition("=")
            if not eq or key not in LINE_OPTIONS:
                raise BatchError(f"{where}: unknown option '{tok}' (options are KEY=VALUE with KEY one of "
                                 f"{', '.join(LINE_OPTIONS)})")
            opts[key] = value
        dataset, _, rest = head.partition(":")
        if rest and dataset in DATASETS:
            src = resolve(rest)
            if not src.is_dir():
                raise BatchError(f"{where}: {src}: {dataset} source folder not found")
            name = opts.get("name", src.name)
            data = output / name / DATA_DIR
            spec = SceneSpec(name, where, data, resolve(opts["gt"]) if "gt" in opts else data / layout.GT_DIR, dataset, src,
                             convert_args=shlex.split(opts.get("convert", "")),
                             masks_args=shlex.split(opts.get("masks_args", "")))
            if "masks" in opts:
                fmt, _, msrc = opts["masks"].partition(":")
                if fmt not in MASK_FORMATS or not msrc:
                    raise BatchError(f"{where}: masks={opts['masks']}: expected FORMAT:FOLDER with FORMAT one of "
                                     f"{', '.join(MASK_FORMATS)} (e.g. masks=cropformer:cropformer_out/{name})")
                spec.masks_format, spec.masks_src = fmt, resolve(msrc)
                if not spec.masks_src.is_dir():
                    raise BatchError(f"{where}: {spec.masks_src}: mask folder not found")
            elif "sam_checkpoint" in opts:
                spec.sam_checkpoint = resolve(opts["sam_checkpoint"])
                if not spec.sam_checkpoint.is_file():
                    raise BatchError(f"{where}: {spec.sam_checkpoint}: SAM checkpoint not found")
            else:
                raise BatchError(f"{where}: a {dataset}:SRC scene needs its 2D masks: masks=FORMAT:FOLDER "
                                 "(cues3d masks import) or sam_checkpoint=FILE (cues3d masks sam)")
        else:
            data = resolve(head)
            if not (data / layout.TRANSFORMS_FILE).is_file():
                raise BatchError(f"{where}: {data}: no transforms.json (not a prepared scene folder; a raw dataset "
                                 f"scene is written {'|'.join(DATASETS)}:SRC masks=FORMAT:FOLDER)")
            for key in ("masks", "sam_checkpoint", "convert", "masks_args"):
                if key in opts:
                    raise BatchError(f"{where}: {key}= applies to {'|'.join(DATASETS)}:SRC lines only")
            name = opts.get("name", data.name)
            spec = SceneSpec(name, where, data, resolve(opts["gt"]) if "gt" in opts else data / layout.GT_DIR)
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name) or name in RESERVED_NAMES:
            raise BatchError(f"{where}: scene name '{name}' is not usable as a folder name under {output} "
                             "(letters, digits, . _ -; set one with name=...)")
        if name in seen:
            raise BatchError(f"{where}: scene name '{name}' is already used at {seen[name]} (set name=... on one)")
        seen[name] = where
        specs.append(spec)
    if not specs:
        raise BatchError(f"{path}: no scenes in the list")
    return specs


# ------------------------------------------------------------------------------------------------ one scene
@dataclass
class TaskConfig:
    """What every scene's task needs besides its SceneSpec (picklable, sent to the workers)."""

    output: Path
    method: str
    ns_train_args: List[str]
    eval_args: List[str]
    cpus: float
    gpus: float
    poll_seconds: float = 1.0


def scene_dir(cfg: TaskConfig, spec: SceneSpec) -> Path:
    return Path(cfg.output) / spec.name


def run_dir(cfg: TaskConfig, spec: SceneSpec) -> Path:
    """Where ns-train writes (``--output-dir DIR --experiment-name <scene> --timestamp run``)."""
    return scene_dir(cfg, spec) / cfg.method / RUN_TIMESTAMP


def has_gt(spec: SceneSpec) -> bool:
    return spec.gt is not None and (Path(spec.gt) / layout.GT_CLASSES_FILE).is_file()


def is_done(cfg: TaskConfig, spec: SceneSpec) -> bool:
    """Skip rule: eval.json exists; for a scene without GT (nothing to evaluate), a finished attempt."""
    if (run_dir(cfg, spec) / EVAL_JSON).is_file():
        return True
    done = scene_dir(cfg, spec) / DONE_FILE
    if done.is_file() and not has_gt(spec):
        try:
            record = json.loads(done.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        return record.get("method") == cfg.method and record.get("evaluated") is False
    return False


def _tool(name: str) -> str:
    """The console script from the environment running this code (a worker's own on a cluster node)."""
    local = Path(sys.executable).parent / name
    found = str(local) if local.exists() else shutil.which(name)
    if found is None:
        raise SceneInputError(f"'{name}' is not installed on {os.uname().nodename} (install cues3d-ns there)")
    return found


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the Ray worker dies (force-cancel, node shutdown), so no ns-train is orphaned."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # not Linux: Ray's own process cleanup is all there is
        pass


def _problem_line(text: str) -> str:
    """The line of a failed command's output that says what went wrong (the one-line input errors first)."""
    lines = [_ANSI_RE.sub("", ln).strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not set(ln) <= set("-─━═ ")]
    for pattern in (r"cues3d: bad input: .*", r"cues3d \S+: .*", r"[\w.]*(Error|Exception)\b.*"):
        hits = [ln for ln in lines if re.match(pattern, ln)]
        if hits:
            return hits[-1]
    return lines[-1] if lines else "(no output)"


class _Reporter:
    """Sends a task's progress to the driver's board actor (fire-and-forget; nothing without a board)."""

    def __init__(self, board, name: str):
        self.board, self.name = board, name

    def __call__(self, **fields: Any) -> None:
        if self.board is not None:
            self.board.update.remote(self.name, fields)


def _run(cmd: Sequence[str], log: Path, report: _Reporter, stage: str, env: Dict[str, str], cwd: Path,
         config_yml: Optional[Path] = None, poll: float = 1.0) -> None:
    """Run one command with its output appended to LOG; raise SceneFailed / SceneInputError naming the problem."""
    cmd = [str(c) for c in cmd]
    with open(log, "a") as fh:
        fh.write(f"\n[cues3d batch {time.strftime('%Y-%m-%d %H:%M:%S')}] $ {shlex.join(cmd)}\n")
        fh.flush()
        start = log.stat().st_size
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=cwd,
                                start_new_session=True, preexec_fn=_die_with_parent)
        try:
            offset, total, phase = start, None, ""
            while proc.poll() is None:
                time.sleep(poll)
                if stage != TRAINING:
                    continue
                with open(log, "rb") as rf:  # nerfstudio's step lines (PYTHONUNBUFFERED makes them arrive live)
                    rf.seek(offset)
                    data = rf.read()
                offset += len(data)
                chunk = data.decode("utf-8", "replace")
                if total is None and config_yml is not None and config_yml.is_file():
                    m = re.search(r"^max_num_iterations: (\d+)", config_yml.read_text(), re.M)
                    total = int(m.group(1)) if m else None
                if "phase 2 at step" in chunk:
                    phase = "phase 2"
                steps = _STEP_RE.findall(chunk)
                if steps:
                    step = int(steps[-1][0])
                    phase = "phase 3" if phase == "phase 2" else phase
                    report(state=TRAINING, step=step, total=total, phase=phase)
                elif phase == "phase 2":
                    report(state=TRAINING, phase=phase, total=total)
        except BaseException:  # Ctrl-C / ray.cancel: stop the command, leave what it wrote
            _stop(proc)
            raise
    if proc.returncode != 0:
        problem = _problem_line(log.read_text(errors="replace")[start:])
        kind = SceneInputError if "bad input" in problem or "not found" in problem else SceneFailed
        raise kind(f"{stage}: {Path(cmd[0]).name} exited with {proc.returncode}: {problem}")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)  # its own session: the command and anything it started
        proc.wait(15)
    except (subprocess.TimeoutExpired, ProcessLookupError):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _has_semantics(data: Path) -> bool:
    return (Path(data) / layout.CLASSES_FILE).is_file() and (Path(data) / layout.SEMANTIC_DIR).is_dir()


def run_scene(spec: SceneSpec, cfg: TaskConfig, board=None) -> Dict[str, Any]:
    """Prepare (if needed), train, vote (if needed) and evaluate one scene. The body of each Ray task."""
    report = _Reporter(board, spec.name)
    if board is not None:
        board.started.remote(spec.name, os.uname().nodename)
    out = scene_dir(cfg, spec)
    out.mkdir(parents=True, exist_ok=True)
    log = out / LOG_FILE
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "160"}
    threads = str(max(1, int(cfg.cpus)))
    env.update(OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    times: Dict[str, float] = {}
    t_all = time.time()

    def timed(stage: str, cmd, **kw) -> None:
        report(state=stage)
        t0 = time.time()
        _run(cmd, log, report, stage, env, out, poll=cfg.poll_seconds, **kw)
        times[stage] = times.get(stage, 0.0) + time.time() - t0

    cues3d = _tool("cues3d")
    if spec.dataset is not None and not (out / PREPARED_FILE).is_file():
        timed(CONVERTING, [cues3d, "convert", spec.dataset, "--src", spec.src, "--dst", spec.data, *spec.convert_args])
        if spec.masks_format is not None:
            # --overwrite: DATA is this batch's own copy (a retry after a partial import must be able to redo it)
            timed(CONVERTING, [cues3d, "masks", "import", "--format", spec.masks_format, "--src", spec.masks_src,
                               "--data", spec.data, "--overwrite", *spec.masks_args])
        else:
            timed(CONVERTING, [cues3d, "masks", "sam", "--data", spec.data, "--checkpoint", spec.sam_checkpoint,
                               "--device", "cuda" if cfg.gpus > 0 else "cpu", "--overwrite", *spec.masks_args])
        safe_io.write_json(out / PREPARED_FILE, {"dataset": spec.dataset, "src": str(spec.src)})

    run = run_dir(cfg, spec)
    train = [_tool("ns-train"), cfg.method, "--data", spec.data, "--output-dir", cfg.output,
             "--experiment-name", spec.name, "--timestamp", RUN_TIMESTAMP, "--vis", "tensorboard"]
    extra = list(cfg.ns_train_args)
    if cfg.gpus == 0 and "--machine.device-type" not in extra:
        train += ["--machine.device-type", "cpu"]
    elif cfg.gpus > 1 and float(cfg.gpus).is_integer() and "--machine.num-devices" not in extra:
        train += ["--machine.num-devices", str(int(cfg.gpus))]
    if list((run / "nerfstudio_models").glob("step-*.ckpt")) and "--load-dir" not in extra:
        train += ["--load-dir", run / "nerfstudio_models"]  # an earlier attempt was interrupted: resume it
    timed(TRAINING, [*train, *extra], config_yml=run / "config.yml")
    if not (run / "config.yml").is_file():
        raise SceneFailed(f"training: ns-train wrote no {run / 'config.yml'} (log: {log})")

    if _has_semantics(spec.data) and not (run / VOTES_FILE).is_file():
        timed(VOTING, [cues3d, "vote", "--load-config", run / "config.yml"])
    evaluated = has_gt(spec)
    if evaluated:
        timed(EVALUATING, [cues3d, "eval", "--load-config", run / "config.yml", "--gt", spec.gt, *cfg.eval_args])
    times["total"] = time.time() - t_all
    result = {"scene": spec.name, "method": cfg.method, "run": str(run), "evaluated": evaluated,
              "eval": str(run / EVAL_JSON) if evaluated else None, "seconds": {k: round(v, 2) for k, v in times.items()},
              "node": os.uname().nodename}
    safe_io.write_json(out / DONE_FILE, result)
    report(state=DONE, seconds=times["total"])
    return result


def run_scene_reporting(spec: SceneSpec, cfg: TaskConfig, board=None) -> Dict[str, Any]:
    """run_scene, with a failure also written to the board (with the log to read) before it propagates to Ray."""
    try:
        return run_scene(spec, cfg, board)
    except (SceneFailed, SceneInputError) as err:
        _Reporter(board, spec.name)(error=str(err))  # the driver decides "failed" (Ray may retry a SceneFailed)
        raise


# ------------------------------------------------------------------------------------------------ the driver
class ProgressBoard:
    """Ray actor the tasks report to (stage, ns-train step, attempt, node); the driver reads it for its table."""

    def __init__(self):
        self.scenes: Dict[str, Dict[str, Any]] = {}

    def started(self, name: str, node: str) -> None:
        entry = self.scenes.setdefault(name, {"attempt": 0})
        entry.update(attempt=entry.get("attempt", 0) + 1, node=node, started=time.time(), state=STARTING,
                     step=None, total=None, phase="", error=None, finished=None)

    def update(self, name: str, fields: Dict[str, Any]) -> None:
        entry = self.scenes.setdefault(name, {"attempt": 1})
        entry.update({k: v for k, v in fields.items() if v is not None or k in ("error",)})
        if fields.get("state") == DONE or fields.get("error"):
            entry["finished"] = time.time()

    def snapshot(self) -> Dict[str, Dict[str, Any]]:
        return self.scenes


def _fmt_seconds(s: Optional[float]) -> str:
    if s is None:
        return ""
    s = int(s)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def _table(specs: Sequence[SceneSpec], rows: Dict[str, Dict[str, Any]], cfg: TaskConfig, max_retries: int):
    from rich.table import Table

    colours = {DONE: "green", FAILED: "red", SKIPPED: "dim", CANCELLED: "yellow", QUEUED: "dim"}
    table = Table(title=f"cues3d batch: {len(specs)} scenes → {cfg.output}")
    for col in ("scene", "state", "progress", "time", "node / note"):
        table.add_column(col, justify="right" if col == "time" else "left", overflow="fold")
    now = time.time()
    for spec in specs:
        r = rows.get(spec.name, {})
        state = r.get("state", QUEUED)
        progress = ""
        if state == TRAINING and r.get("step") is not None:
            total = r.get("total")
            progress = f"step {r['step']} of {total}" if total else f"step {r['step']}"
        if state == TRAINING and r.get("phase"):
            progress = f"{progress} ({r['phase']})".strip()
        if state == DONE and isinstance(r.get("result"), dict):
            progress = ", ".join(f"{k} {_fmt_seconds(v)}" for k, v in r["result"]["seconds"].items() if k != "total")
        if r.get("attempt", 1) > 1:
            progress = f"{progress} attempt {r['attempt']}/{max_retries + 1}".strip()
        started = r.get("started")
        took = r.get("seconds") or ((r.get("finished") or now) - started if started else None)
        note = r.get("error") or r.get("note") or r.get("node") or ""
        table.add_row(spec.name, f"[{colours.get(state, 'cyan')}]{state}", progress, _fmt_seconds(took), note)
    return table


def _connect(address: str, object_store_mb: int, num_cpus: Optional[int]) -> bool:
    """ray.init; returns True when this process started the Ray instance (and so must shut it down)."""
    import ray

    kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR", ignore_reinit_error=True)
    if address == "local":
        # A private instance on this machine; a small object store (tasks exchange only small dicts): Ray's
        # default takes 30 % of RAM, which a laptop or a 2-core CI machine cannot spare.
        ray.init(address="local", object_store_memory=object_store_mb * 1024 ** 2, num_cpus=num_cpus, **kwargs)
        return True
    ray.init(address=address, **kwargs)
    return False


def _check_resources(cfg: TaskConfig, address: str) -> None:
    import ray

    total = ray.cluster_resources()
    gpus, cpus = total.get("GPU", 0.0), total.get("CPU", 0.0)
    where = "this machine" if address == "local" else f"the Ray cluster at {address}"
    problems = []
    if cfg.gpus > gpus:
        problems.append(f"each scene asks for {cfg.gpus:g} GPU(s) and {where} has {gpus:g}"
                        + ("; pass --gpus-per-scene 0 to train on CPU (e.g. --method cues3d-tiny)" if gpus == 0 else ""))
    if cfg.cpus > cpus:
        problems.append(f"each scene asks for {cfg.cpus:g} CPUs and {where} has {cpus:g}; lower --cpus-per-scene")
    if problems:
        if address == "local":
            raise BatchError("; ".join(problems))
        from nerfstudio.utils.rich_utils import CONSOLE

        # An autoscaling cluster may add the nodes once the tasks ask for them: warn, don't stop.
        CONSOLE.print(f"[yellow]cues3d batch: {'; '.join(problems)} now (tasks wait until it has them)")


def _write_batch_file(cfg: TaskConfig, specs, rows, started: float) -> None:
    out = {"method": cfg.method, "wall_seconds": round(time.time() - started, 2),
           "scenes": [{"scene": s.name, "where": s.where, "log": str(scene_dir(cfg, s) / LOG_FILE),
                       "run": str(run_dir(cfg, s)), **{k: v for k, v in rows.get(s.name, {}).items()}}
                      for s in specs]}
    # The driver rewrites this live status file twice a second: rename-over-temp keeps it whole for readers, and
    # it is no user result, so it skips safe_io's fsyncs (slow on a loaded disk, and they delayed Ctrl-C).
    tmp = Path(cfg.output) / (BATCH_FILE + ".tmp")
    tmp.write_text(json.dumps(out, indent=2, default=str))
    tmp.replace(Path(cfg.output) / BATCH_FILE)


def run_batch(cmd, console) -> int:
    """The driver: submit the scenes not done yet, show the live table, summarize. Returns the exit code.

    Args:
        cmd: The batch settings (the fields of :class:`cues3d_ns.cli.batch.Batch`).
        console: A rich console for the live table and the messages.
    """
    started = time.time()
    output = Path(cmd.output).resolve()
    extra = list(cmd.ns_train_args)
    vis = extra[extra.index("--vis") + 1] if "--vis" in extra[:-1] else ""
    if "viewer" in vis:
        raise BatchError("--vis viewer keeps ns-train serving the viewer after training, so a scene never ends; "
                         "use tensorboard or wandb")
    if cmd.gpus_per_scene < 0 or cmd.cpus_per_scene <= 0 or cmd.max_retries < 0:
        raise BatchError("--gpus-per-scene must be >= 0, --cpus-per-scene > 0, --max-retries >= 0")
    cfg = TaskConfig(output, cmd.method, extra, shlex.split(cmd.eval_args), cmd.cpus_per_scene, cmd.gpus_per_scene)
    specs = parse_scene_list(cmd.scenes, output)
    output.mkdir(parents=True, exist_ok=True)
    rows: Dict[str, Dict[str, Any]] = {}
    todo = []
    for s in specs:
        if is_done(cfg, s):
            evaluated = (run_dir(cfg, s) / EVAL_JSON).is_file()
            rows[s.name] = {"state": SKIPPED, "note": f"{EVAL_JSON} exists" if evaluated else "trained before (no GT)"}
        else:
            todo.append(s)
    console.print(f"cues3d batch: {len(specs)} scenes, {len(specs) - len(todo)} done before (skipped), "
                  f"{len(todo)} to run ({cmd.method}, {cmd.gpus_per_scene:g} GPU + {cmd.cpus_per_scene:g} CPU each)")

    interrupted = False
    if todo:
        interrupted = _run_on_ray(cmd, cfg, specs, todo, rows, console, started)
    _write_batch_file(cfg, specs, rows, started)

    failed = [s for s in specs if rows.get(s.name, {}).get("state") == FAILED]
    for s in failed:
        console.print(f"[red]{s.name} failed[/red] ({s.where}): {rows[s.name].get('error')}\n"
                      f"    log: {scene_dir(cfg, s) / LOG_FILE}")
    evals = [(s.name, run_dir(cfg, s) / EVAL_JSON) for s in specs if (run_dir(cfg, s) / EVAL_JSON).is_file()]
    if evals:
        from cues3d_ns.runs.eval_summary import write_summary

        write_summary([p for _, p in evals], output / SUMMARY_MD, names=[n for n, _ in evals],
                      title=f"cues3d batch {output.name}: {cmd.method}", console=console)
        console.print(f"Wrote {output / SUMMARY_MD} and {output / SUMMARY_MD.replace('.md', '.csv')} "
                      f"({len(evals)} of {len(specs)} scenes evaluated)")
    if interrupted:
        kept = [s.name for s in specs if rows.get(s.name, {}).get("state") in (DONE, SKIPPED)]
        console.print(f"[yellow]Interrupted: running scenes cancelled; finished runs kept ({', '.join(kept) or 'none'}). "
                      "Run the same command again to go on.")
        return 130
    return 1 if failed else 0


def _run_on_ray(cmd, cfg: TaskConfig, specs, todo, rows, console, started: float) -> bool:
    """Submit one Ray task per scene and follow them; True when interrupted (Ctrl-C)."""
    import ray
    from rich.live import Live

    def on_sigterm(signum, frame):  # Slurm's scancel / time limit, kill: cancel like Ctrl-C
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    own = _connect(cmd.address, cmd.object_store_mb, cmd.local_cpus)
    try:
        _check_resources(cfg, cmd.address)
        board = ray.remote(ProgressBoard).options(num_cpus=0).remote()
        task = ray.remote(run_scene_reporting)
        pending = {}
        for s in todo:
            ref = task.options(num_cpus=cfg.cpus, num_gpus=cfg.gpus, max_retries=cmd.max_retries,
                               retry_exceptions=[SceneFailed], name=f"cues3d-batch:{s.name}").remote(s, cfg, board)
            pending[ref] = s
            rows[s.name] = {"state": QUEUED}
        last_state: Dict[str, str] = {}
        final: set = set()  # scenes whose task Ray has finished (the board may still hold an attempt's state)
        interrupted = False
        with Live(_table(specs, rows, cfg, cmd.max_retries), console=console, refresh_per_second=2,
                  transient=False) as live:
            try:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                    board_rows = ray.get(board.snapshot.remote())
                    for name, r in board_rows.items():
                        if name not in final:
                            rows[name] = {**rows.get(name, {}), **r}
                    for ref in ready:
                        s = pending.pop(ref)
                        final.add(s.name)
                        rows[s.name].update(board_rows.get(s.name, {}))
                        rows[s.name]["finished"] = rows[s.name].get("finished") or time.time()
                        try:
                            result = ray.get(ref)
                            rows[s.name].update(state=DONE, seconds=result["seconds"]["total"], result=result)
                            if result["evaluated"] and not Path(result["eval"]).is_file():
                                rows[s.name]["note"] = (f"{result['eval']} written on {result['node']} is not visible "
                                                        "here: the output must be on storage shared by all nodes")
                        except ray.exceptions.RayTaskError as err:
                            cause = getattr(err, "cause", None)
                            msg = str(cause) if isinstance(cause, (SceneFailed, SceneInputError)) else \
                                _problem_line(str(err))
                            rows[s.name].update(state=FAILED, error=msg)
                        except ray.exceptions.RayError as err:  # worker or node lost beyond the retries
                            rows[s.name].update(state=FAILED, error=f"{type(err).__name__}: {_problem_line(str(err))}")
                    for s in specs:  # one line per change of state, for logs (Slurm output files) and non-terminals
                        state = rows.get(s.name, {}).get("state")
                        if state != last_state.get(s.name) and state not in (QUEUED, None):
                            if state != SKIPPED or last_state.get(s.name) is None:
                                live.console.print(f"{s.name}: {state}"
                                                   + (f" ({rows[s.name].get('error')})" if state == FAILED else ""))
                            last_state[s.name] = state
                    live.update(_table(specs, rows, cfg, cmd.max_retries))
                    _write_batch_file(cfg, specs, rows, started)
            except KeyboardInterrupt:
                interrupted = True
                live.console.print("[yellow]Ctrl-C: cancelling the running scenes (finished runs stay)…")
                for ref in pending:
                    ray.cancel(ref)  # raises KeyboardInterrupt inside the task: it stops its ns-train and returns
                if pending:
                    ray.wait(list(pending), num_returns=len(pending), timeout=30)
                for s in pending.values():
                    rows[s.name].update(state=CANCELLED, note="cancelled (checkpoints kept: a re-run resumes)")
                live.update(_table(specs, rows, cfg, cmd.max_retries))
        console.print()
        return interrupted
    finally:
        if own:
            ray.shutdown()
        signal.signal(signal.SIGTERM, previous)
