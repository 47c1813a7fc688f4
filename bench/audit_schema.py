"""The audit's schema-driven cases (``bench/audit.py``): schemathesis over every operation of the
server's own ``/openapi.json``, ``examples`` cases each in its positive and negative modes."""

from __future__ import annotations

import contextlib
from typing import Any

import httpx
from audit_record import Tally, log

# ---- schema-driven cases ---------------------------------------------------------------------


def schema_cases(base: str, examples: int, tally: Tally) -> dict[str, int]:
    """schemathesis over every operation of ``/openapi.json``; cases per operation and mode."""
    import schemathesis
    from schemathesis import GenerationMode

    raw = httpx.get(f"{base}/openapi.json", timeout=30).json()
    schema = schemathesis.openapi.from_dict(raw)
    per_operation: dict[str, int] = {}
    for result in schema.get_all_operations():
        operation = result.ok()
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            name = f"{operation.label} [{mode.value}]"
            per_operation[name] = run_operation(operation, mode, name, base, examples, tally)
            log(f"schema {name}: {per_operation[name]} cases")
    return per_operation


def run_operation(
    operation: Any, mode: Any, name: str, base: str, examples: int, tally: Tally
) -> int:
    import hypothesis

    count = 0

    @hypothesis.settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(hypothesis.HealthCheck),
        phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate],
    )
    @hypothesis.given(case=operation.as_strategy(generation_mode=mode))
    def run(case: Any) -> None:
        nonlocal count
        count += 1
        try:
            response = case.call(base_url=base, timeout=60)
        except Exception as exc:  # the server hung up or never answered
            tally.add(name, "transport error", f"{type(exc).__name__}: {exc}")
            return
        tally.add(name, response.status_code, response.text)

    with contextlib.suppress(hypothesis.errors.Unsatisfiable):  # nothing to make invalid
        run()
    return count
