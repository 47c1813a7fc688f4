"""What the audit records (``bench/audit.py``): the statuses of a family of cases and the cases
that got a server error (``Tally``), the server's resident memory, and its log lines."""

from __future__ import annotations

import collections
import sys
import time
from pathlib import Path
from typing import Any

# ---- tally -----------------------------------------------------------------------------------


class Tally:
    """Statuses of one family of cases; the cases that got a server error, kept."""

    def __init__(self, keep_cases: bool = False, allowed: frozenset[str] | None = None) -> None:
        self.statuses: collections.Counter[str] = collections.Counter()
        self.failures: list[dict[str, Any]] = []
        self.cases: dict[str, str] | None = {} if keep_cases else None
        self.allowed = allowed  # given: every other status is a failure (the soak's 200 / 503)

    def add(self, name: str, status: int | str, detail: str = "") -> None:
        self.statuses[str(status)] += 1
        if self.cases is not None:
            self.cases[name] = str(status)
        server_error = isinstance(status, int) and status >= 500 and status not in (503, 504)
        unexpected = self.allowed is not None and str(status) not in self.allowed
        if server_error or unexpected or status in ("1011", "transport error"):
            self.failures.append({"case": name, "status": status, "detail": detail[:300]})

    def summary(self) -> dict[str, Any]:
        server_errors = sum(
            n
            for status, n in self.statuses.items()
            if len(status) == 3 and status.isdigit() and int(status) >= 500  # not WS close codes
        )
        return {
            "cases": sum(self.statuses.values()),
            "5xx": server_errors,
            "5xx_other_than_503_504": len(
                [f for f in self.failures if isinstance(f["status"], int)]
            ),
            "ws_1011": self.statuses.get("1011", 0),
            "transport_errors": self.statuses.get("transport error", 0),
            "by_status": dict(sorted(self.statuses.items())),
            "failures": self.failures[:50],
            **({"by_case": self.cases} if self.cases is not None else {}),
        }


def rss_bytes(pid: int) -> int:
    """Resident memory of ``pid`` and its children (psutil when installed, else /proc)."""
    try:
        import psutil
    except ImportError:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise ProcessLookupError(pid) from None
    process = psutil.Process(pid)
    return sum(p.memory_info().rss for p in (process, *process.children(recursive=True)))


def log(message: str) -> None:
    print(f"[audit {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)
