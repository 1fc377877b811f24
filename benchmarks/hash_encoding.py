"""Per-call time of the torch hash encodings: nerfstudio's ``HashEncoding`` against ``FastHashEncoding``.

    python benchmarks/hash_encoding.py [--rays 1024] [--repeats 7]

For each of cues3d-tiny's hash grids (the two proposal networks, Nerfacto's field, the instance field), at its
samples per ray for one render chunk of ``--rays`` rays: forward without a gradient (renders, phase 2, the proposal
networks' no-update steps) and forward + backward (training). Checks that the values are equal and prints a table
of median milliseconds. Run it as the product runs: ``OMP_NUM_THREADS`` as you train, and with or without
``cues3d_ns.method.cpu_memory.keep_freed_memory`` (``--keep-freed-memory``, what CPU runs do by default).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from nerfstudio.field_components.encodings import HashEncoding

from cues3d_ns.method.config import cues3d_tiny_config
from cues3d_ns.method.cpu_memory import keep_freed_memory
from cues3d_ns.method.encodings import FastHashEncoding


def _grids(rays: int):
    """(name, HashEncoding kwargs, positions per call) of cues3d-tiny's grids."""
    m = cues3d_tiny_config().pipeline.model
    kw = lambda levels, log2, res: dict(num_levels=levels, min_res=16, max_res=res, log2_hashmap_size=log2,  # noqa: E731
                                        features_per_level=2, implementation="torch")
    grids = []
    for i, (args, samples) in enumerate(zip(m.proposal_net_args_list, m.num_proposal_samples_per_ray)):
        grids.append((f"proposal network {i + 1}", kw(args["num_levels"], args["log2_hashmap_size"], args["max_res"]),
                      rays * samples))
    grids.append(("Nerfacto field", kw(m.num_levels, m.log2_hashmap_size, m.max_res), rays * m.num_nerf_samples_per_ray))
    grids.append(("instance field", kw(m.instance_num_levels, m.instance_log2_hashmap_size, m.instance_max_res),
                  rays * m.instance_samples_per_ray))
    return grids


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rays", type=int, default=1024, help="rays per call (cues3d-tiny renders 1,024 per chunk)")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--keep-freed-memory", action="store_true", help="call keep_freed_memory() first")
    args = parser.parse_args()
    if args.keep_freed_memory:
        print("keep_freed_memory:", keep_freed_memory())
    torch.manual_seed(0)
    print(f"threads={torch.get_num_threads()} rays/call={args.rays}")
    print(f"{'grid':<20}{'positions':>10}{'no grad: nerfstudio':>22}{'ours':>8}{'fwd+bwd: nerfstudio':>22}{'ours':>8}")
    for name, kwargs, n in _grids(args.rays):
        theirs, ours = HashEncoding(**kwargs), FastHashEncoding(**kwargs)
        ours.load_state_dict(theirs.state_dict())
        x = torch.rand(n, 3)
        with torch.no_grad():
            assert torch.equal(ours(x), theirs(x)), name

        def no_grad(enc):
            with torch.no_grad():
                enc(x)

        def with_grad(enc):
            enc.zero_grad()
            enc(x).sum().backward()

        row = [_median_ms(lambda e=e: f(e), args.repeats) for f in (no_grad, with_grad) for e in (theirs, ours)]
        print(f"{name:<20}{n:>10,}{row[0]:>22.1f}{row[1]:>8.1f}{row[2]:>22.1f}{row[3]:>8.1f}")


if __name__ == "__main__":
    main()
