"""Runs inside the container (its own Python, stdlib only), as the smoke test's health check.

Passes when the service is healthy and ready with every default table, and closed-loop paths from
the paper's start (0, 0, 0, 0) to the goal (1, 1) reach it within 0.1 mm: on the default table and
on the relative one (which is given the goal).
"""

import json
import sys
import urllib.request

BASE = "http://127.0.0.1:8000"
GOAL = {"x": 1.0, "y": 1.0}


def fetch(path: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    headers = {"content-type": "application/json"}
    request = urllib.request.Request(BASE + path, data=data, headers=headers)
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.load(response)


def main() -> int:
    fetch("/healthz")
    served = sorted(fetch("/readyz")["tables"])
    start = {"x": 0, "y": 0, "psi": 0, "phi": 0}
    ok = {"default", "paper", "relative"} <= set(served)
    for name, body in (("default", {"start": start}), ("relative", {"start": start, "goal": GOAL})):
        path = fetch(f"/v1/tables/{name}/path", body)
        error = path["terminal_error"]
        print(
            f"{name}: path ends at ({path['x'][-1]:.5f}, {path['y'][-1]:.5f}), "
            f"terminal error {error * 1e3:.4f} mm, cost {path['cost']:.4f}"
        )
        ok = ok and path["reached"] and error <= 1e-4 and len(path["x"]) == 11
    print(f"served {served}: {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
