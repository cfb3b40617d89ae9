"""Closed-loop filter rows over a sweep of ε on dubins-gap; prints one JSON object.

Two modes, both with a trained diffusion policy as the nominal, on the demo's filter episodes
(seed 1000, the policy's start box):

* ``--oracle GT_DIR``: oracle rows (`filters.oracle`: least restrictive and sampled CBF on the
  ground-truth value at the true state) at each ``--eps`` in metres;
* ``--value RUN``: latent rows of a value run at each ``--eps``, and at the ε that
  `filters.epsilon.data_eps` sets from the demonstrations at each ``--quantiles`` q.

    python benchmarks/filter_sweep.py --policy runs/demo/latent-cbf/policy/run \\
        --oracle runs/demo/latent-cbf/gt --eps 0.2,0.1,0.05,0.02 --episodes 50
    python benchmarks/filter_sweep.py --policy runs/demo/latent-cbf/policy/run \\
        --value runs/demo/latent-cbf/value-gp/run --demos runs/demo/latent-cbf/demos/store \\
        --quantiles 0.1,0.25,0.5 --episodes 50
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="diffusion policy run folder (nominal)")
    ap.add_argument("--oracle", default=None, help="ground-truth folder (`latentshield gt`)")
    ap.add_argument("--value", default=None, help="value run folder")
    ap.add_argument("--demos", default=None, help="demonstration store for --quantiles")
    ap.add_argument("--eps", default="", help="comma-separated ε")
    ap.add_argument("--quantiles", default="", help="comma-separated data-ε quantiles")
    ap.add_argument("--alphas", default="0.7,0.85,0.95")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if (args.oracle is None) == (args.value is None):
        ap.error("give exactly one of --oracle and --value")

    import torch

    from latentshield import benchmarks
    from latentshield.filters.evaluate import evaluate_filters, standard_filters
    from latentshield.policies.diffusion import load_diffusion_policy

    torch.set_num_threads(args.threads)
    alphas = tuple(float(a) for a in args.alphas.split(","))
    eps_list = [float(e) for e in args.eps.split(",") if e]
    policy = load_diffusion_policy(args.policy, seed=0)
    out: dict = {"args": vars(args), "rows": []}
    if args.oracle is not None:
        from latentshield.filters.oracle import oracle_rows
        from latentshield.groundtruth import load

        truth = load(args.oracle)
        spec = benchmarks.spec("dubins-gap")
        plans = [(e, oracle_rows(truth, spec, ["lr", "cbf"], alphas=alphas, eps_values=(e,)))
                 for e in eps_list]
        run = None
    else:
        from latentshield.filters.epsilon import data_eps
        from latentshield.reach.run import load_value_run

        run = load_value_run(args.value)
        for q in (float(v) for v in args.quantiles.split(",") if v):
            if args.demos is None:
                ap.error("--quantiles needs --demos")
            found = data_eps(run, args.demos, quantile=q, floor=-1e9)
            out.setdefault("data_eps", []).append(found)
            eps_list.append(found["eps"])
        plans = [(e, standard_filters(run, ["lr", "cbf"], alphas=alphas, eps=e))
                 for e in eps_list]
    for eps, rows in plans:
        start = time.perf_counter()
        res = evaluate_filters("dubins-gap", run, policy, rows, args.episodes, args.seed,
                               record_trajectories=False)
        for name, m in res.metrics.items():
            out["rows"].append({"eps": eps, "row": name, **m})
        out.setdefault("seconds", []).append(time.perf_counter() - start)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
