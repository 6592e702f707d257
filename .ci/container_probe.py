"""Runs inside the container (its own Python, stdlib only), as the smoke test's health check.

Passes when the service is healthy and ready, and a closed-loop path on the default table from the
paper's start (0, 0, 0, 0) reaches the goal (1, 1) within 0.1 mm.
"""

import json
import sys
import urllib.request

BASE = "http://127.0.0.1:8000"


def fetch(path: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(BASE + path, data=data, headers={"content-type": "application/json"})
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.load(response)


def main() -> int:
    fetch("/healthz")
    served = sorted(fetch("/readyz")["tables"])
    path = fetch("/v1/tables/default/path", {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}})
    end = (path["x"][-1], path["y"][-1])
    print(f"served {served}; default path ends at ({end[0]:.5f}, {end[1]:.5f}), "
          f"terminal error {path['terminal_error'] * 1e3:.4f} mm, cost {path['cost']:.4f}")
    ok = {"default", "paper"} <= set(served) and path["reached"] and path["terminal_error"] <= 1e-4 and len(path["x"]) == 11
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
