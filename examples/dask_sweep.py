"""A parameter sweep on a Dask cluster: how much of the pulse each intruder material transmits.

    python examples/dask_sweep.py [--size 20] [--workers 2] [--out out/dask_sweep]

Starts a local Dask cluster (on a real cluster, give its scheduler's address instead:
``--scheduler tcp://host:8786``), runs ``single_intruder`` for every intruder material on its
workers, writes sweep.json, sweep.md and sweep.png (``partition.transmitted`` against the
material), and prints the transmitted fraction per material. The same sweep from the shell:

    topopt-gran sweep single_intruder --set intruder=tc,steel,brass,ptfe --scheduler local \\
        --plot partition.transmitted --out out/sweep
"""
import argparse
import contextlib
import json

from topopt_gran.studies.sweep import sweep
from topopt_gran.studies.sweep_report import output, write_outputs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=20, help="rows and columns of the packing (default 20)")
    ap.add_argument("--t-end", type=float, default=1.2e-3, help="end time in s (default 1.2e-3)")
    ap.add_argument("--workers", type=int, default=2, help="local Dask workers (default 2)")
    ap.add_argument("--scheduler", default=None, help="address of a running Dask scheduler (default: start one)")
    ap.add_argument("--out", default="out/dask_sweep", help="output directory (default out/dask_sweep)")
    args = ap.parse_args(argv)

    with contextlib.ExitStack() as stack:
        address = args.scheduler
        if address is None:
            from distributed import LocalCluster

            cluster = stack.enter_context(LocalCluster(n_workers=args.workers, threads_per_worker=1,
                                                       processes=True, dashboard_address=None))
            address = cluster.scheduler_address
        result = sweep("single_intruder", [("intruder", ["tc", "steel", "brass", "ptfe"])],
                       fixed={"rows": args.size, "cols": args.size, "t_end": args.t_end}, scheduler=address)
    write_outputs(result, args.out, plot_key="partition.transmitted")
    transmitted = {row["params"]["intruder"]: output(row, "partition.transmitted") for row in result["rows"]}
    print(json.dumps({"executor": result["executor"], "transmitted": transmitted,
                      "workers": sorted({row["worker"] for row in result["rows"]}), "files": result["files"]},
                     indent=2))
    return transmitted


if __name__ == "__main__":
    main()
