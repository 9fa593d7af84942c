"""B3, scale: CSG variants and D-CSG at n in {1,000; 10,000}, m = 10 n, 100 incidences per
element (up to 10^6), k = 50, batch 1; the peak memory of each case (a fresh subprocess
per case, :mod:`.memory`), how time grows with nnz, D-CSG's per-step statistics
(:mod:`.sparse`) and a profile of its torch path; then the same incidences as
probabilistic coverage. Every figure is also given in SpMV units (one scipy CSR product
over the same incidence in float32, :func:`~.harness.spmv_unit`, timed in the same rounds).

The flat-gain part (issue 21): D-CSG on weighted coverage with target weights U(0, 1),
each element covering exactly 100 targets (n = 10^4, m = 10^5, nnz = 10^6), and costs not
tied to the values, U(0, 20) and U(0, 0.5), in eval and in train mode, forward + backward.

Every size's cases run in the same interleaved rounds: the scaling exponent compares
sizes, so a change of machine load must hit them alike.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from comparisons.tooling.bench import memory
from comparisons.tooling.bench.definition import (
    Benchmark,
    Case,
    Instance,
    Measured,
    Part,
    Target,
)
from comparisons.tooling.bench.harness import (
    DTYPE,
    SPMV,
    Echo,
    Run,
    Setting,
    Sizes,
    b3_instance,
    in_spmv,
    ratio,
    solver_case,
    spmv_case,
    timed_forward_backward,
    weighted_instance,
)
from comparisons.tooling.bench.passes import (
    GAIN_PASS,
    INDEX_STREAM,
    SCATTER_PASS,
    gain_pass,
    index_stream,
    scatter_pass,
)
from comparisons.tooling.bench.sparse import (
    dcsg_entry_passes,
    dcsg_step_changes,
    sparse_products_alone,
)
from comparisons.tooling.tables import fmt

LAM = 1.0


def _train_case(setting: Setting) -> Run:
    """D-CSG in train mode (Gumbel noise, seed 0), forward + backward."""
    from solvers import make

    solver = make("dcsg", setting.problem, seed=0).train()
    return timed_forward_backward(solver, setting.w, setting.probe)


TRAIN = "dcsg train forward + backward"
CASES = {
    "csg": Case(solver_case("csg")),
    "csg full re-evaluation": Case(solver_case("csg", incremental=False)),
    "dcsg forward": Case(solver_case("dcsg", seed=0)),
    "dcsg forward + backward": Case(solver_case("dcsg", backward=True, seed=0)),
    "dcsg torch path forward + backward": Case(solver_case("dcsg", backward=True, seed=0,
                                                           fused=False)),
    TRAIN: Case(_train_case),
    "sparse products of dcsg alone": Case(sparse_products_alone),
}
B3_CASES = tuple(CASES)
B3_PROBABILISTIC_CASES = ("csg", "dcsg forward + backward")
FLAT_COSTS = ((0.0, 20.0), (0.0, 0.5))  # U(low, high), not tied to the values


FLAT_CASES = {case: CASES[case] for case in ("csg", "dcsg forward + backward", TRAIN)}
UNIT = Case(spmv_case)  # every part's SpMV unit, in the same rounds as its cases
# the floor table's cost of one pass (.passes), beside the unit in the D-CSG parts
PASS_CASES = {GAIN_PASS: Case(gain_pass), SCATTER_PASS: Case(scatter_pass),
              INDEX_STREAM: Case(index_stream)}
ROUNDS = {"": "b3_repeats"}  # every size's cases in the same rounds (Part.together)
PROFILED = "dcsg torch path forward + backward"  # the fused path is one opaque call


def _setting(f: Any, w: torch.Tensor, k: int, probe: torch.Tensor) -> Setting:
    from solvers import Problem

    return Setting(Problem(f, k=k, lam=LAM), w, probe)


def _instances(kind: str) -> Any:
    def build(sizes: Sizes) -> list[Instance]:
        out = []
        for n, m, nnz in sizes.b3_sizes:
            f, w, build_seconds = b3_instance(n, m, nnz, kind)
            probe = torch.from_numpy(np.random.default_rng(5).standard_normal(n)).to(DTYPE)
            out.append(Instance(f"n={n}", _setting(f, w, sizes.b3_k, probe), build_seconds,
                                {"n": n, "m": m, "nnz": f.nnz}))
        return out
    return build


def _flat_instances(sizes: Sizes) -> list[Instance]:
    """The last weighted size (:func:`~.harness.weighted_instance`), once per cost range."""
    n, m, per_element = sizes.weighted_sizes[-1]
    f, _, _, build_seconds = weighted_instance(n, m, per_element)
    probe = torch.from_numpy(np.random.default_rng(5).standard_normal(n)).to(DTYPE)
    out = []
    for i, (low, high) in enumerate(FLAT_COSTS):
        w = torch.from_numpy(np.random.default_rng(n + 30 + i).uniform(low, high, n)).to(DTYPE)
        costs = f"U({fmt(low)}, {fmt(high)})"
        out.append(Instance(f"n={n}, costs {costs}", _setting(f, w, sizes.b3_k, probe),
                            build_seconds, {"n": n, "m": m, "nnz": f.nnz, "costs": costs}))
    return out


def _in_spmv(m: Measured, case: str) -> dict[str, float | None]:
    """The case's time, forward and backward in SpMV units (the instance's own unit)."""
    unit = m.seconds(SPMV)
    return {"spmv_seconds": unit, "spmv_units": in_spmv(m.seconds(case), unit),
            "forward_spmv_units": in_spmv(m.phase(case, "forward"), unit),
            "backward_spmv_units": in_spmv(m.phase(case, "backward"), unit)}


def memory_probe(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one B3 case once in this process (``spec``: ``n``, ``m``, ``nnz``, ``k``,
    ``case``, ``profile``): its peak RSS and the RSS just before
    (:func:`.memory.peak_memory`). Called in a fresh subprocess per case."""
    torch.set_num_threads(1)
    f, w, _ = b3_instance(spec["n"], spec["m"], spec["nnz"])
    setting = _setting(f, w, spec["k"], torch.ones(f.n, dtype=DTYPE))
    run = CASES[spec["case"]].make(setting)
    return memory.peak_memory(run, profile=bool(spec.get("profile")))


def _size_rows(m: Measured, sizes: Sizes, echo: Echo) -> tuple[list[dict[str, Any]], Any]:
    """One size's rows, with the peak memory of each case; and the profile, if taken."""
    from solvers import make

    fields = m.instance.fields
    n, m_, nnz = next(s for s in sizes.b3_sizes if s[0] == fields["n"])  # as requested
    largest = (n, m_, nnz) == sizes.b3_sizes[-1]
    rows, profile = [], None
    for case in B3_CASES:
        spec: dict[str, Any] = {}
        profiled = largest and case == PROFILED
        if sizes.memory_all_cases or profiled:
            echo(f"  B3 n={n}: peak memory of {case!r} in a subprocess"
                 + (", then its profile" if profiled else ""))
            spec = memory.in_subprocess({"n": n, "m": m_, "nnz": nnz, "k": sizes.b3_k,
                                         "case": case, "profile": profiled})
            profile = spec.get("profile", profile)
        peak = spec.get("peak_rss_bytes")
        rows.append({**m.row(case), "ratio_to_full_csg": m.ratio(case, "csg full re-evaluation"),
                     "peak_rss_mib": memory.mib(peak),
                     "extra_rss_mib": memory.mib(None if peak is None
                                                 else peak - spec["baseline_rss_bytes"]),
                     "memory_error": spec.get("error"), **_in_spmv(m, case)})
    setting: Setting = m.instance.value
    size = {**fields, "build_seconds": m.instance.build_seconds,
            "spmv_seconds": m.seconds(SPMV),
            "csg_selected": int(make("csg", setting.problem)(setting.w).sum()),
            "seconds": {case: m.seconds(case) for case in B3_CASES},
            "dcsg_step_changes": dcsg_step_changes(setting.problem, setting.w)}
    return rows, (size, profile)


def _growth(per_size: list[dict[str, Any]]) -> tuple[dict[str, float], dict[str, Any]]:
    """The exponent of time against nnz between the first and last sizes, and the line
    through both (``t = fixed + per_incidence * nnz``: an exponent below 1 with a positive
    fixed part is a per-solve cost independent of nnz)."""
    scaling: dict[str, float] = {}
    affine: dict[str, dict[str, float]] = {}
    if len(per_size) >= 2:
        a, b = per_size[0], per_size[-1]
        for case in B3_CASES:
            ta, tb = a["seconds"][case], b["seconds"][case]
            scaling[case] = math.log(tb / ta) / math.log(b["nnz"] / a["nnz"])
            slope = (tb - ta) / (b["nnz"] - a["nnz"])
            affine[case] = {"fixed_seconds": ta - slope * a["nnz"],
                            "per_incidence_ns": 1e9 * slope}
    return scaling, affine


def _result(sizes: Sizes, measured: dict[str, list[Measured]], echo: Echo) -> dict[str, Any]:
    rows, per_size, profile = [], [], []
    for m in measured["coverage"]:
        size_rows, (size, taken) = _size_rows(m, sizes, echo)
        rows += size_rows
        per_size.append(size)
        profile = taken if taken is not None else profile
    scaling, affine = _growth(per_size)
    probabilistic = [{**m.row(case), **_in_spmv(m, case)} for m in measured["probabilistic"]
                     for case in B3_PROBABILISTIC_CASES]
    flat = [{**m.row(case), **_in_spmv(m, case)} for m in measured["flat gain"]
            for case in FLAT_CASES]
    floors = [_floor_row(m, "B3") for m in measured["coverage"]] + [
        _floor_row(m, f"flat gain, costs {m.instance.fields['costs']}")
        for m in measured["flat gain"]]
    return {"build_seconds": {str(s["n"]): s["build_seconds"] for s in per_size},
            "rows": rows, "sizes": per_size, "scaling_exponent": scaling,
            "affine_fit": affine,
            "dcsg_profile": {"n": per_size[-1]["n"], "case": PROFILED, "top_ops": profile},
            "probabilistic_rows": probabilistic, "flat_gain_rows": flat,
            "dcsg_floor_rows": floors}


FLOORED = "dcsg forward + backward"


def _floor_row(m: Measured, instance: str) -> dict[str, Any]:
    """D-CSG's step-structure floor on one instance (:func:`.sparse.dcsg_entry_passes`)
    beside the measured time of the default solver, forward + backward, in SpMV units."""
    setting: Setting = m.instance.value
    passes = dcsg_entry_passes(setting.problem, setting.w)
    spmv = _in_spmv(m, FLOORED)
    unit = m.seconds(SPMV)
    gain, scatter, stream = (in_spmv(m.seconds(case), unit)
                             for case in (GAIN_PASS, SCATTER_PASS, INDEX_STREAM))
    measured = None  # each pass at its kind's bare cost, a store at the cheaper of the two
    if gain is not None and scatter is not None:
        measured = (passes["read_passes"] * gain + passes["add_passes"] * scatter
                    + passes["store_passes"] * min(gain, scatter))
    return {"instance": instance, "n": m.instance.fields["n"],
            "nnz": m.instance.fields["nnz"], **passes, **spmv,
            "gain_pass_spmv": gain, "scatter_pass_spmv": scatter, "index_stream_spmv": stream,
            # the floor if every pass cost no more than one bare gain pass
            "floor_at_gain_pass_spmv": None if gain is None else passes["passes"] * gain,
            "floor_at_pass_costs_spmv": measured,
            "spmv_per_pass": ratio(spmv["spmv_units"], passes["passes"]),
            "forward_spmv_per_pass": ratio(spmv["forward_spmv_units"],
                                           passes["forward_passes"]),
            "backward_spmv_per_pass": ratio(spmv["backward_spmv_units"],
                                            passes["backward_passes"])}


def _settings(sizes: Sizes, measured: dict[str, list[Measured]]) -> dict[str, Any]:
    return {"function": "WeightedCoverage, unweighted, uniformly random incidences "
                        "(the probabilistic-coverage table: the same incidences with "
                        "detection probabilities U(0.2, 0.9))",
            "k": sizes.b3_k, "lam": LAM, "batch": 1,
            "costs": "U(0.05, 0.4) x singleton value", "rounds": sizes.b3_repeats,
            "sizes": [list(s) for s in sizes.b3_sizes],
            "spmv_unit": "one scipy CSR product A @ v over the instance's (n, m) incidence, "
                         "float32, timed in the same rounds",
            "flat_gain": "WeightedCoverage, n = {}, m = {}, {} targets per element, target "
                         "weights U(0, 1); costs U(0, 20) and U(0, 0.5); k = {}, lam = {}, "
                         "default tau".format(*sizes.weighted_sizes[-1], sizes.b3_k, LAM)}


def _last(result: dict[str, Any], case: str, to: str = "csg") -> float | None:
    seconds = result["sizes"][-1]["seconds"]
    return ratio(seconds[case], seconds[to])


def _n(result: dict[str, Any]) -> int:
    return result["sizes"][-1]["n"]


def _peak(result: dict[str, Any]) -> float | None:
    return next((r["peak_rss_mib"] for r in result["rows"] if r["n"] == _n(result)
                 and r["case"] == "dcsg forward + backward"), None)


def _spmv_of(rows: list[dict[str, Any]], case: str, **match: Any) -> float | None:
    return next((r["spmv_units"] for r in rows if r["case"] == case
                 and all(r[k] == v for k, v in match.items())), None)


def _flat_target(costs: str, case: str) -> Target:
    mode = "train" if case == TRAIN else "eval"
    return Target(lambda r: f"issue 21: D-CSG forward + backward ({mode}) <= 100 SpMV on "
                            f"the flat-gain instance, costs {costs} (n = "
                            f"{r['flat_gain_rows'][0]['n']})",
                  lambda r: _spmv_of(r["flat_gain_rows"], case, costs=costs),
                  lambda v: v <= 100, applies=lambda r: bool(r.get("flat_gain_rows")))


TARGETS = (
    Target(lambda r: f"D-CSG forward + backward <= 5x CSG (n = {_n(r)}, incremental CSG; "
                     f"D-CSG's torch path: {fmt(_last(r, PROFILED))}x, its sparse products "
                     f"alone: {fmt(_last(r, 'sparse products of dcsg alone'))}x)",
           lambda r: _last(r, "dcsg forward + backward"), lambda v: v <= 5),
    Target(lambda r: f"D-CSG forward + backward <= 5x CSG (n = {_n(r)}, CSG re-evaluating "
                     f"every gain)",
           lambda r: _last(r, "dcsg forward + backward", "csg full re-evaluation"),
           lambda v: v <= 5),
    Target(lambda r: f"n = {_n(r)} at batch 1 under 2 GiB peak (D-CSG forward + backward, "
                     f"whole process)", _peak, lambda v: v < 2048),
    Target("D-CSG time grows about linearly in nnz (exponent of time against nnz in 0.8-1.2)",
           lambda r: r["scaling_exponent"]["dcsg forward + backward"],
           lambda e: 0.8 <= e <= 1.2, applies=lambda r: bool(r["scaling_exponent"])),
    *(Target(lambda r, case=case, mode=mode: f"issue 21: D-CSG forward + backward ({mode}) "
                                              f"<= 20 SpMV on B3's instance (n = {_n(r)})",
             lambda r, case=case: _spmv_of(r["rows"], case, n=_n(r)), lambda v: v <= 20)
      for case, mode in (("dcsg forward + backward", "eval"), (TRAIN, "train"))),
    *(_flat_target(f"U({fmt(low)}, {fmt(high)})", case) for low, high in FLAT_COSTS
      for case in ("dcsg forward + backward", TRAIN)),
)

NOTES = (
    "csg is the default solver: on CPU the compiled lazy greedy (f.compiled_greedy; "
    "stale gains bound fresh ones); 'csg full re-evaluation' evaluates "
    "every gain at every step (the torch loop, incremental=False), as each D-CSG step "
    "must (its relaxed point moves in every coordinate).",
    "Peak memory: a fresh subprocess per case, which builds the instance, resets the "
    "kernel's peak-RSS mark (Linux clear_refs) and runs the case once; peak_rss_mib "
    "is the whole process's peak during the case (Python, torch, the instance "
    "included), extra_rss_mib that peak minus the RSS just before the case.",
    "'dcsg forward' and 'dcsg forward + backward' run the default solver in eval mode: on "
    "CPU the compiled kernels of solvers.dcsg_fused (numba; per step only the moved, "
    "re-evaluated and supported coordinates' entries are touched); 'dcsg train forward + "
    "backward' the same in train mode (Gumbel noise, seed 0). 'dcsg torch "
    "path' is the same solver with fused=False: four sparse products per step.",
    "'sparse products of dcsg alone': the 4 k sparse matrix-vector products of the torch "
    "path's batch-1 closed form (2 per step forward, 2 backward) and nothing else, the "
    "floor of that form, with torch's CSR kernels on the incidence read from f.matrix(); "
    "dcsg_step_changes: per D-CSG step (DifferentiableCSG.trajectory), the coordinates whose "
    "factor 1 - s_i changes, those with a non-zero softmax probability (the backward's "
    "cotangent lives there) and the share of targets each covers: what an update restricted "
    "to them would still have to touch. 'restricted gains update': that share of random "
    "targets' entries added into the gains (expand + index_add), against 'whole gains "
    "product', one CSR product over every incidence; each the median of 20 interleaved "
    "rounds.",
    "The profile: torch.profiler over one torch-path D-CSG forward + backward at "
    "the largest size (in the memory subprocess, after its measured run), "
    "operations by self CPU time (the profiler's overhead inflates small ops; "
    "_UnrolledDCSG's self time is the Python of its steps).",
    "scaling_exponent: log(time ratio) / log(nnz ratio) between the two sizes; "
    "affine_fit: the line through both sizes, fixed seconds per solve plus "
    "nanoseconds per incidence (a large fixed part makes the exponent sub-linear).",
    "probabilistic_rows: the same incidences as probabilistic coverage (detection "
    "probabilities U(0.2, 0.9)), CSG (the default, compiled) and D-CSG forward + backward, "
    "timed the same way; no target is set on them.",
    "SpMV units: each time divided by the median time of one scipy CSR product A @ v over "
    "the same instance's incidence (float32, random v; the mean of 10 products per round) "
    "measured in the same interleaved rounds (spmv_seconds in the JSON): the unit of work "
    "of issue 21, so the figures compare across machines better than seconds.",
    "flat_gain_rows (issue 21): D-CSG forward + backward with the default solver (default "
    "tau, seed 0) in eval mode (no noise) and in train mode (Gumbel noise), and CSG, on "
    "weighted coverage with each element covering exactly the same number of random "
    "targets and costs not tied to the values; the 20 and 100 SpMV targets are issue 21's "
    "goals for this work, stated here before they are met.",
    "The floor table (dcsg_floor_rows): the passes over the incidence D-CSG's steps cannot "
    "skip (sparse.dcsg_entry_passes) beside the measured time; 'one gain pass' is every "
    "element's exact gain summed once by the compiled kernels' own loop over a float32 "
    "table, 'index stream' the same rows' index reads alone (bench.passes), both timed in "
    "the same rounds as the unit. 'floor at one gain pass each' is the floor's passes at "
    "that cost: what an exact kernel would take if none of its passes wrote anything. "
    "'one scatter pass' adds every element's value into a float32 table at its targets in "
    "the same loop; 'floor at bare pass costs' prices each pass by what it does at its "
    "random targets: reads (the forward's gains, the backward's product) at one gain "
    "pass, adds (the backward's spread, the forward's update of a P) at one scatter pass, "
    "the backward's undo (stores) at the cheaper of the two.",
)

B3 = Benchmark(
    name="B3", title="scale: n up to 10,000, m = 10 n, up to 10^6 incidences, k = 50",
    parts={"coverage": Part(_instances("coverage"), {**CASES, SPMV: UNIT, **PASS_CASES},
                            ROUNDS),
           "probabilistic": Part(_instances("probabilistic"),
                                 {**{case: CASES[case] for case in B3_PROBABILISTIC_CASES},
                                  SPMV: UNIT}, ROUNDS),
           "flat gain": Part(_flat_instances, {**FLAT_CASES, SPMV: UNIT, **PASS_CASES},
                             ROUNDS)},
    baseline="csg", result=_result, settings=_settings, targets=TARGETS, notes=NOTES,
)
