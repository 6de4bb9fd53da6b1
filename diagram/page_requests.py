"""What a request of the picking page's API means: the fields of a POST body (a click, the
hand's command) and of a probe's query, each checked, or a ``RequestError`` naming the bad
value and what it must be. No transport here (diagram/web_handlers.py serves)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping

from tornado.web import HTTPError

from diagram.types import CLICK_MODES

NUMBER = "a finite number"
# A POST body's fields: what each must be (NUMBER, bool or the choices) and its default
# (None: required).
CLICK_BODY = {"u": (NUMBER, None), "v": (NUMBER, None), "stamp": (NUMBER, None),
              "mode": (CLICK_MODES, "point"), "preview": (bool, False)}
HAND_BODY = {"command": (("open", "close"), None)}
PROBE_QUERY = (("u", "column"), ("v", "row"), ("stamp", "the image's X-Stamp, s"))


class RequestError(HTTPError):
    """A refused request: the HTTP status and a message naming what was wrong; a ``refusal``
    ("host", "token", "origin", "content-type") is counted; ``details`` join the JSON answer."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None,
                 refusal: str | None = None, **details: object):
        super().__init__(int(status))
        self.status, self.message, self.headers = int(status), message, dict(headers or {})
        self.refusal, self.details = refusal, details


def parse_body(body: bytes, fields: Mapping[str, tuple]) -> dict:
    """A POST body checked against ``fields`` (CLICK_BODY, HAND_BODY), or RequestError(400)
    naming the bad field and what it must be."""
    names = ", ".join(fields)
    try:
        data = json.loads(body.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise RequestError(400, f"body is not UTF-8 text ({error.reason} at byte "
                                f"{error.start})") from None
    except json.JSONDecodeError as error:
        raise RequestError(400, f"body is not valid JSON: {error.msg} at line {error.lineno} "
                                f"column {error.colno}; expected an object of {names}") from None
    except RecursionError:
        raise RequestError(400, "body JSON is nested too deeply; expected a flat object") from None
    if not isinstance(data, dict):
        raise RequestError(400, f"body must be a JSON object of {names}; got a JSON "
                                f"{_json_kind(data)}")
    if set(data) - set(fields):
        raise RequestError(400, f"unknown field {sorted(set(data) - set(fields))[0]!r}; "
                                f"allowed fields are {names}")
    out = {}
    for name, (kind, default) in fields.items():
        value = out[name] = data.get(name, default)
        what = NUMBER if kind is NUMBER else "true or false" if kind is bool else (
            f"one of {', '.join(kind)}")
        if name not in data and default is None:
            raise RequestError(400, f"missing field {name!r}: expected {what}" + (
                " (u = column, v = row in image pixels, stamp = image stamp in s)"
                if kind is NUMBER else ""))
        if kind is NUMBER and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise RequestError(400, f"field {name!r} must be {what}, got a JSON "
                                    f"{_json_kind(value)}")
        if kind is NUMBER:
            out[name] = float(value) if isinstance(value, float) or abs(value) < 1e308 else (
                math.inf)  # an int too large for a float
            if not math.isfinite(out[name]):
                raise RequestError(400, f"field {name!r} must be {what}, got {out[name]!r}")
        elif not (isinstance(value, bool) if kind is bool else isinstance(value, str)
                  and value in kind):
            raise RequestError(400, f"field {name!r} must be {what}; got {value!r}"[:200])
    return out


def parse_click_body(body: bytes) -> tuple[float, float, float]:
    """(u, v, stamp) of a POST /api/click body, or RequestError(400) naming the bad field."""
    click = parse_body(body, CLICK_BODY)
    return click["u"], click["v"], click["stamp"]


def parse_probe_query(arguments: Mapping[str, list[bytes]]) -> list[float]:
    """(u, v, stamp) of GET /api/probe's query (Tornado's query_arguments), each once and a
    finite number, or RequestError(400)."""
    values = []
    for name, what in PROBE_QUERY:
        given = arguments.get(name)
        try:
            values.append(float(given[-1]) if given and len(given) == 1 else math.nan)
        except ValueError:
            values.append(math.nan)
        if not math.isfinite(values[-1]):
            shown = "missing" if not given else repr(given[-1][:40].decode("utf-8", "replace"))
            raise RequestError(400, f"{name}={shown}: /api/probe needs ?u=&v=&stamp=, each one "
                                    f"finite number ({name} = {what})")
    return values


def _json_kind(value: object) -> str:
    if isinstance(value, bool):
        return f"boolean ({json.dumps(value)})"
    return {type(None): "null", str: "string", list: "array", dict: "object"}.get(
        type(value), "number")
