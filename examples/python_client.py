#!/usr/bin/env python3
"""Submit a job from Python, follow it, and print its tables (metahrl.Client over gRPC).

    make python                                   # the package, into .venv-py
    ./target/release/metahrl coordinator --token secret &
    .venv-py/bin/python examples/python_client.py --url 127.0.0.1:50051 --token secret examples/tiny.json

The job is a job file (as examples/*.json), a built-in preset's name ("quick", "paper"), or
omitted for examples/tiny.json. `--list` prints the jobs instead.
"""

import argparse
import json
import os

import metahrl


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("job", nargs="?", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny.json"))
    ap.add_argument("--url", default="127.0.0.1:50051")
    ap.add_argument("--token", default=os.environ.get("METAHRL_TOKEN"))
    ap.add_argument("--list", action="store_true", help="list the jobs and exit")
    args = ap.parse_args()
    with metahrl.Client(args.url, args.token) as client:
        if args.list:
            for j in client.list():
                print(j["job_id"], j["status"], j["spec"]["name"])
            return
        job = client.submit(args.job)
        print("submitted", job["job_id"], "planned env steps", job["planned_env_steps"])
        last = None
        for p in client.watch(job["job_id"]):
            line = f'{p["status"]:9} {p["stage"]:9} {p["unit"]} {p["iteration"]}/{p["iterations_total"]}'
            if line != last:
                print(line, flush=True)
                last = line
        results = client.results(job["job_id"])
        print("status", results["status"], "digest", results["results_digest"])
        for row in results["table1"]:
            print("table1", row["preset"], row["skill"], row["init"], f'{row["mean"]:.1f} ± {row["std"]:.1f}')
        for row in results["table2"]:
            print("table2", row["setting"], row["init"], f'success {row["success_fraction"]:.2f}')
        if not results["table1"] and not results["table2"]:
            print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
