"""Keep secrets out of the logs: ``?api_key=...`` is written as ``api_key=[redacted]``.

Browsers cannot set headers on a WebSocket, so ``/chat`` takes its key from the query string,
and uvicorn's access log (``uvicorn.access``) and its WebSocket log lines (``uvicorn.error``)
print the path with the query. The filter rewrites the arguments of those records in place, so
their formatters (uvicorn's ``AccessFormatter`` reads the 5-tuple of arguments) still work.
"""

from __future__ import annotations

import logging
import re

SECRET_QUERY = re.compile(
    r"((?:^|[?&;])(?:api_key|api-key|apikey|access_token|key)=)[^&;\s\"']*", re.I
)
REDACTED = "[redacted]"
LOGGERS = ("uvicorn.access", "uvicorn.error", "uvicorn")


def redact(text: str) -> str:
    return SECRET_QUERY.sub(lambda m: m.group(1) + REDACTED, text)


class RedactSecrets(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {
                k: redact(v) if isinstance(v, str) else v for k, v in record.args.items()
            }
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        return True


_FILTER = RedactSecrets()


def install_log_redaction() -> None:
    """Attach the filter to uvicorn's loggers (idempotent; after uvicorn configured logging)."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if _FILTER not in logger.filters:
            logger.addFilter(_FILTER)
