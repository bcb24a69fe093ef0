"""Log hygiene for both sites: no secret in a query string and no forged line reaches a log (issue 15, items 7, 10).

Every log record, whoever logs it (telecath, uvicorn's WebSocket request lines at INFO, uvicorn's access log if
someone turns it on, FastAPI, viser), has

- the query string of every URL-like token redacted (``/ws?token=abc`` -> ``/ws?<redacted>``): telecath never
  puts a secret in a URL, but a client may, and uvicorn logs the request line with its query string;
- its control characters escaped (``\\n`` -> ``\\\\n``, ``\\x1b`` -> ``\\\\x1b``): a name or reason with a newline
  cannot forge a log line, even where the boundary check (``app.protocol.messages.check_plain_text``) does not
  apply, e.g. an exception's text.

It is installed as the *log record factory* (:func:`logging.setLogRecordFactory`), not as a filter on some
handlers: a filter only sees the records of the handlers it is attached to, and uvicorn configures its own
handlers (``propagate: False``) after we start. The factory wraps whatever factory was installed before and
cleans each record's string arguments (uvicorn's access formatter reads them directly) and its message
(:meth:`logging.LogRecord.getMessage`, which every formatter calls). Hand-written: the stdlib has no redaction.
"""

from __future__ import annotations

import logging
import re
from typing import Any

__all__ = ["clean_log_text", "install_log_hygiene", "redact_query_strings"]

# A "?" right after a path-ish character and followed by a query: everything up to whitespace or a quote.
# "is it running? (x)" and "'what?'" are left alone.
_QUERY = re.compile(r"(?<=[\w/.~%\-])\?[^\s\"'<>]+")
_CONTROL = re.compile("[\x00-\x08\x0a-\x1f\x7f-\x9f\u2028\u2029]")  # tab stays
REDACTED = "?<redacted>"


def redact_query_strings(text: str) -> str:
    return _QUERY.sub(REDACTED, text)


def _escape(m: re.Match[str]) -> str:
    return m.group().encode("unicode_escape").decode("ascii")


def clean_log_text(text: str) -> str:
    """``text`` with query strings redacted and control characters escaped: one safe log line."""
    return _CONTROL.sub(_escape, redact_query_strings(text))


class _CleanRecord(logging.LogRecord):
    def getMessage(self) -> str:  # the stdlib's name
        return clean_log_text(super().getMessage())


def _clean_args(args: Any) -> Any:
    if isinstance(args, tuple):
        return tuple(redact_query_strings(a) if isinstance(a, str) else a for a in args)
    return args


def install_log_hygiene() -> None:
    """Wrap the current log record factory (idempotent; both sites call it when their app is built)."""
    previous = logging.getLogRecordFactory()
    if getattr(previous, "telecath_clean", False):
        return

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = previous(*args, **kwargs)
        record.args = _clean_args(record.args)
        if type(record) is logging.LogRecord:
            record.__class__ = _CleanRecord
        return record

    factory.telecath_clean = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(factory)
