"""Log hygiene (issue 15, items 7 and 10): query strings are redacted from every log line, uvicorn's WebSocket
request lines at INFO included, and control characters are escaped, on both sites' real uvicorn servers."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.log_hygiene import clean_log_text

SECRET = "s3cret-token-in-a-query-string"


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


@pytest.fixture
def uvicorn_lines() -> Iterator[Callable[[], _Lines]]:
    """``attach()``, after the server is built (uvicorn's dictConfig replaces its loggers' handlers): a handler
    beside uvicorn's own, formatting each record as a log line."""
    h = _Lines()
    loggers = [logging.getLogger(n) for n in ("uvicorn", "uvicorn.error", "uvicorn.access")]

    def attach() -> _Lines:
        for lg in loggers:
            lg.addHandler(h)
        return h

    try:
        yield attach
    finally:
        for lg in loggers:
            lg.removeHandler(h)


@pytest.mark.parametrize("site_kind", ["operation", "surgery"])
def test_query_strings_are_redacted_from_uvicorns_request_lines(
    site_kind: str,
    surgery: Callable[..., Any],
    serve: Callable[..., Any],
    link_token: str,
    uvicorn_lines: Callable[[], _Lines],
    caplog: pytest.LogCaptureFixture,
    wait: Any,
    tmo: Callable[[float], float],
) -> None:
    """A client sending a token in a query string: uvicorn logs the WebSocket request line at INFO (as
    ``telecath ... `` runs it, log_level info); the line names the path but not the token."""
    from app.operation_site.server import create_app as operation_app
    from app.operation_site.settings import OperationSettings

    caplog.set_level(logging.INFO)
    if site_kind == "surgery":
        s = surgery()
        app = s.app
        s.stop()  # serve it again at INFO, as the CLI does
        served = serve(app, log_level="info")
        path = "/ws/control"
    else:
        s = surgery()
        served = serve(
            operation_app(OperationSettings(link_token=link_token, surgery_url=s.ws_url, port=0)), log_level="info"
        )
        path = "/ws"
    lines = uvicorn_lines()
    url = f"{served.ws_url}{path}?token={SECRET}&x=1"
    with connect(url, open_timeout=tmo(5)) as c, pytest.raises(ConnectionClosed):  # refused: no credentials
        c.send('{"type": "join", "v": 1, "token": "not-a-valid-invitation-token"}')
        while True:
            c.recv(timeout=tmo(5))
    # this client's request line (the operation site's own link to the surgery site, in this process, logs
    # '"WebSocket /ws/control"' too)
    mine = (f'"WebSocket {path}?', f'"WebSocket {path}"')
    line = wait(lambda: [x for x in lines.lines if x.find(mine[0]) >= 0 or x.find(mine[1]) >= 0], 5, "the line")[0]
    assert f'"WebSocket {path}?<redacted>"' in line
    everything = lines.lines + [r.getMessage() for r in caplog.records]
    assert everything and not [x for x in everything if SECRET in x]


def test_control_characters_are_escaped_in_every_log_line(sites: Any, caplog: pytest.LogCaptureFixture) -> None:
    """A reason with a newline that got past the boundary (an exception's text, say) is logged on one line."""
    caplog.set_level(logging.INFO)
    forged = "stop\n12:00:00 WARNING app.surgery_site.server safety emergency_stop: forged (disarmed)\x1b[2J"
    logging.getLogger("app.surgery_site.server").warning("safety %s: %s", "stop", forged)
    record = caplog.records[-1]
    assert "\n" not in record.getMessage() and "\x1b" not in record.getMessage()
    assert "\\n12:00:00" in record.getMessage() and "\\x1b[2J" in record.getMessage()
    assert caplog.text.count("\n") == len(caplog.records)  # one line per record


@pytest.mark.parametrize(
    ("text", "clean"),
    [
        ("GET /ws?token=abc HTTP/1.1", "GET /ws?<redacted> HTTP/1.1"),
        ('"WebSocket /ws/control?a=1&b=2" [accepted]', '"WebSocket /ws/control?<redacted>" [accepted]'),
        ("https://h.example:8800/api/recordings/x?k=v", "https://h.example:8800/api/recordings/x?<redacted>"),
        ("is the site running? (no answer)", "is the site running? (no answer)"),
        ("a\r\nb\tc\u2028", "a\\r\\nb\tc\\u2028"),
    ],
)
def test_clean_log_text(text: str, clean: str) -> None:
    assert clean_log_text(text) == clean
