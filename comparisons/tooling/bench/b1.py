"""B1, the seed's setting: CSG, D-CSG forward and forward + backward at n = 15, k = 5."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from comparisons.tooling.bench.harness import (
    BENCHMARKS,
    DTYPE,
    Echo,
    Sizes,
    clock,
    interleaved,
    make_target,
    random_costs,
    ratio,
    timed_forward,
    timed_forward_backward,
)


# ------------------------------------------------------------------------------- B1
def bench_b1(sizes: Sizes, echo: Echo) -> dict[str, Any]:
    """B1: CSG against D-CSG on the seed's ``n = 15, k = 5`` coverage instance."""
    from comparisons.learning.scenarios import make_scenario
    from solvers import Problem, make

    start = clock()
    scenario = make_scenario("coverage", n=15, seed=0)
    build = clock() - start
    f = scenario.f
    problem = Problem(f, k=5, lam=1.0)
    w = random_costs(f, np.random.default_rng(0), (), 0.2, 0.8)
    probe = torch.from_numpy(np.random.default_rng(1).standard_normal(f.n)).to(DTYPE)
    csg = make("csg", problem)
    dcsg = make("dcsg", problem, seed=0).eval()
    times = interleaved({
        "csg": timed_forward(csg, w),
        "dcsg forward": timed_forward(dcsg, w),
        "dcsg forward + backward": timed_forward_backward(dcsg, w, probe),
    }, sizes.b1_repeats, warmup=3)
    base = times["csg"]["solve"]
    rows = [
        {"case": "csg", "seconds": base, "ratio_to_csg": 1.0},
        {"case": "dcsg forward", "seconds": times["dcsg forward"]["solve"],
         "ratio_to_csg": ratio(times["dcsg forward"]["solve"], base)},
        {"case": "dcsg forward + backward", "seconds": times["dcsg forward + backward"]["total"],
         "forward_seconds": times["dcsg forward + backward"]["forward"],
         "backward_seconds": times["dcsg forward + backward"]["backward"],
         "ratio_to_csg": ratio(times["dcsg forward + backward"]["total"], base)},
    ]
    fb = rows[2]["ratio_to_csg"]
    return {
        "title": "B1: " + BENCHMARKS["B1"],
        "settings": {"function": repr(f), "k": 5, "lam": 1.0, "batch": 1,
                     "costs": "U(0.2, 0.8) x singleton value", "dcsg": "tau=0.1, eval mode",
                     "rounds": sizes.b1_repeats},
        "build_seconds": build,
        "rows": rows,
        "targets": [make_target("D-CSG forward + backward <= 3x CSG", fb,
                                fb is not None and fb <= 3)],
        "notes": ["The seed reports D-CSG 20-30x slower than CSG in this setting."],
    }
