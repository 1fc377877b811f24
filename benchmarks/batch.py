"""Wall time of the same scenes run one after another vs ``cues3d batch`` on this machine, and the expected scaling
on N GPUs from the per-scene times (prints tables).

    python benchmarks/batch.py [--output /tmp/cues3d-batch-bench] [--scenes 3] [--frames 12 --width 64 --height 48]
                               [--iterations 24] [--cpus-per-scene 1] [--gpus-per-scene 0]

Both runs do the same work per scene (``ns-train`` then ``cues3d eval``, the commands ``cues3d batch`` runs):

* serial: a plain loop over the scenes, each run with all of this machine's cores (``OMP_NUM_THREADS`` = cores),
  as a hand-written shell loop would;
* batch: ``cues3d batch --address local``, one Ray task per scene asking for ``--cpus-per-scene`` cores (and
  ``--gpus-per-scene`` GPUs), so ``cores / cpus-per-scene`` scenes run at once.

Expected scaling: with per-scene times t_i and N GPUs (one scene per GPU at a time), Ray's queue gives a wall
time close to the greedy longest-first makespan of the t_i over N workers plus Ray's start-up; that is what the
last table prints, from the per-scene times measured by the batch run, plus ``S / N`` rounded up rounds for S
equal scenes (e.g. the paper's 12 ScanNet + 8 ScanNet++ + 6 Replica scenes).
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def makespan(times, workers: int) -> float:
    """Greedy longest-first schedule of ``times`` on ``workers`` identical workers (what a FIFO queue approaches)."""
    loads = [0.0] * workers
    for t in sorted(times, reverse=True):
        heapq.heapreplace(loads, loads[0] + t)
    return max(loads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", type=Path, default=Path("/tmp/cues3d-batch-bench"))
    parser.add_argument("--scenes", type=int, default=3, help="generated scenes (cues3d synth seeds 0..N-1)")
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--height", type=int, default=48)
    parser.add_argument("--iterations", type=int, default=24, help="cues3d-tiny iterations per scene")
    parser.add_argument("--cpus-per-scene", type=float, default=1.0)
    parser.add_argument("--gpus-per-scene", type=float, default=0.0)
    args = parser.parse_args()

    from cues3d_ns.runs.batch import SceneSpec, TaskConfig, run_scene

    out = args.output.resolve()
    scenes = out / "scenes"
    names = [f"room{i}" for i in range(args.scenes)]
    for i, name in enumerate(names):
        if not (scenes / name / "transforms.json").is_file():
            subprocess.run([str(BIN / "cues3d"), "synth", "--output", str(scenes / name), "--frames", str(args.frames),
                            "--width", str(args.width), "--height", str(args.height), "--seed", str(i)],
                           check=True, capture_output=True)
    lst = scenes / "scenes.txt"
    lst.write_text("\n".join(names) + "\n")
    switch = max(1, args.iterations // 2)
    train = ["--max-num-iterations", str(args.iterations), "--pipeline.phase-switch-step", str(switch),
             "--steps-per-save", "100000", "--steps-per-eval-batch", "100000", "--steps-per-eval-image", "100000",
             "--steps-per-eval-all-images", "100000", "--pipeline.datamanager.train-num-rays-per-batch", "256",
             "--pipeline.min-accumulation", "0.0"]
    eval_args = ["--min-accumulation", "0.0", "--depth-tolerance", "1000"]  # untrained geometry: score all pixels
    cores = os.cpu_count() or 1

    # Serial: the same per-scene work (cues3d_ns.runs.batch.run_scene, no Ray), all cores for each scene in turn.
    serial_dir = out / "serial"
    cfg = TaskConfig(serial_dir, "cues3d-tiny", train, eval_args, cpus=float(cores), gpus=args.gpus_per_scene)
    serial = {}
    t0 = time.perf_counter()
    for name in names:
        spec = SceneSpec(name, f"{lst}", scenes / name, scenes / name / "gt")
        serial[name] = run_scene(spec, cfg)["seconds"]
    serial_wall = time.perf_counter() - t0
    serial_load = os.getloadavg()[1]  # 5-minute load average at the end of the part: was the machine shared?

    # cues3d batch on a local Ray instance.
    batch_dir = out / "batch"
    cmd = [str(BIN / "cues3d"), "batch", "--scenes", str(lst), "--output", str(batch_dir), "--method", "cues3d-tiny",
           "--gpus-per-scene", f"{args.gpus_per_scene:g}", "--cpus-per-scene", f"{args.cpus_per_scene:g}",
           "--eval-args=" + " ".join(eval_args), "--", *train]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "COLUMNS": "160"})
    batch_wall = time.perf_counter() - t0
    batch_load = os.getloadavg()[1]
    if proc.returncode != 0:
        raise SystemExit(f"cues3d batch failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    state = {s["scene"]: s for s in json.loads((batch_dir / "batch.json").read_text())["scenes"]}
    per_scene = {n: json.loads((batch_dir / n / "done.json").read_text())["seconds"] for n in names}
    slots = max(1, int(cores // args.cpus_per_scene))

    print(f"{args.scenes} scenes ({args.frames} frames {args.width}x{args.height}, cues3d-tiny {args.iterations} "
          f"iterations, train + eval), {cores} cores, {slots} at once in the batch")
    print(f"{'scene':>8} | serial train s | serial eval s | serial total s | batch train s | batch eval s | batch total s")
    print("-" * 104)
    for n in names:
        s, b = serial[n], per_scene[n]
        print(f"{n:>8} | {s.get('training', 0):14.1f} | {s.get('evaluating', 0):13.1f} | {s['total']:14.1f} | "
              f"{b.get('training', 0):13.1f} | {b.get('evaluating', 0):12.1f} | {b['total']:13.1f}")
    print()
    print(f"{'run':>28} | wall s | vs serial | 5-min load average at its end ({cores} cores)")
    print("-" * 84)
    print(f"{'serial (all cores each)':>28} | {serial_wall:6.1f} | 1.00x     | {serial_load:.1f}")
    print(f"{'cues3d batch':>28} | {batch_wall:6.1f} | {serial_wall / batch_wall:.2f}x     | {batch_load:.1f}")
    if max(serial_load, batch_load) > cores + 0.5:
        print(f"(the machine was shared with other work: a load above {cores} slows both parts, unevenly)")
    times = [per_scene[n]["total"] for n in names]
    overhead = batch_wall - makespan(times, slots)
    print(f"{'batch overhead':>28} | {overhead:6.1f} | (wall - makespan of its per-scene times on {slots} slots: "
          "Ray start/stop, driver, summary)")
    print()
    mean_t = sum(times) / len(times)
    print("Expected wall on N GPUs (one scene per GPU at a time; greedy longest-first makespan + the overhead above)")
    print(f"{'N':>4} | these {len(times)} scenes s | 26 scenes of {mean_t:.0f} s (paper's 12+8+6) s | rounds")
    print("-" * 72)
    for n in (1, 2, 4, 8, 13, 26):
        print(f"{n:>4} | {makespan(times, n) + overhead:17.1f} | {makespan([mean_t] * 26, n) + overhead:36.1f} | "
              f"{math.ceil(26 / n)}")
    states = ", ".join(f"{k} {v['state']}" for k, v in state.items())
    print(f"\nbatch states: {states}; outputs under {out}")


if __name__ == "__main__":
    main()
