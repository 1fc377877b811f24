"""Scale of a trained run's rendered instance logits, per training view (prints a table).

    python benchmarks/logit_scale.py --load-config RUN/config.yml [--views 0 25 50 | --every 5]

Only ``--pipeline.model.instance-logit-decay`` (10⁻³ by default since session 20; 0 = the paper's loss) bounds the
logits' scale.
Past ~18 nats between the two best slots the softmax is exactly 0 / 1 in float32, and a ray stuck on the wrong
slot gets no gradient from phase 1's Hungarian loss at all (``cues3d_ns.core.losses.logit_decay``); phase 3 then
starts from a cross-entropy of 34 to 51,464 (sessions 17-18). Over the pixels phase 2 back-projects (accumulation
at least ``--pipeline.min-accumulation``) this prints the largest |logit|, the median and 90th percentile of the
gap between the two best slots, and the share of (pixel, slot) pairs whose probability is below 1e-8. On the
tabletop room at step 999 the pooled 90th-percentile gap was 11 nats on the run that grouped best, 40 on machine
seed 1 and 10,245 on the run whose phase 1 collapsed (README, "A bound on the instance logits").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def _columns(gap: np.ndarray, largest: float, dead_share: float) -> str:
    """The table's columns after the view name: pixels, largest |logit|, top-2 gap median / 90th pct, dead share."""
    return (f"{gap.shape[0]:6d} | {largest:12.0f} | {np.median(gap):16.1f} | {np.quantile(gap, 0.9):18.1f} | "
            f"{dead_share:19.0%}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--load-config", type=Path, required=True, help="the run's config.yml")
    parser.add_argument("--views", type=int, nargs="+", default=[0, 25, 50], help="training-view indices")
    parser.add_argument("--every", type=int, default=0, help="use every N-th training view instead of --views")
    args = parser.parse_args()

    # DM-NeRF's epsilon in the Hungarian BCE: a slot below it has a flat log-probability there.
    from cues3d_ns.core.losses import EPS_LOG
    from cues3d_ns.runs.session import load_pipeline

    _, pipeline, _ = load_pipeline(args.load_config, test_mode="test")
    pipeline.model.config.output_instance_logits = True
    floor = pipeline.config.min_accumulation
    dataset = pipeline.datamanager.train_dataset
    names = dataset._dataparser_outputs.image_filenames
    print(f"{'view':>12} | pixels | max |logit| | top-2 gap median | top-2 gap 90th pct | slots with p < {EPS_LOG:g}")
    print("-" * 96)
    views = range(0, len(names), args.every) if args.every > 0 else args.views
    pooled_gap, pooled_max, pooled_dead, pooled_pairs = [], 0.0, 0, 0
    for i in views:
        with torch.no_grad():
            out = pipeline.model.get_outputs_for_camera(dataset.cameras[i : i + 1])
        logits = out["instance_logits"].reshape(-1, out["instance_logits"].shape[-1]).float()
        logits = logits[out["accumulation"].reshape(-1) >= floor]
        if logits.shape[0] == 0:
            print(f"{Path(names[i]).stem:>12} | {0:6d} | nothing rendered with accumulation >= {floor}")
            continue
        top2 = logits.topk(2, dim=-1).values
        gap = (top2[:, 0] - top2[:, 1]).cpu().numpy()
        largest = float(logits.abs().max())
        dead = int((torch.softmax(logits, dim=-1) < EPS_LOG).sum())
        pooled_gap.append(gap)
        pooled_max = max(pooled_max, largest)
        pooled_dead += dead
        pooled_pairs += logits.numel()
        print(f"{Path(names[i]).stem:>12} | {_columns(gap, largest, dead / logits.numel())}")
    if pooled_gap:
        print("-" * 96)
        print(f"{'all pixels':>12} | {_columns(np.concatenate(pooled_gap), pooled_max, pooled_dead / pooled_pairs)}")


if __name__ == "__main__":
    main()
