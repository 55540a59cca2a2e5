"""The console's one page: ``static/console.html`` with its script and style put inline, so the
browser fetches nothing but the page and its event stream (it works offline; no CDN, no build
step). The charts are plain canvas drawing in ``static/console.js``.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

#: The page's Content-Security-Policy: its own inline script and style, requests to itself only.
CSP = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; connect-src 'self'; "
       "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


def _static(name: str) -> str:
    return resources.files("rig.console").joinpath("static", name).read_text(encoding="utf-8")


@cache
def html() -> str:
    """The whole page, one document."""
    page = _static("console.html")
    page = page.replace("/*CONSOLE_CSS*/", _static("console.css"))
    return page.replace("/*CONSOLE_JS*/", _static("console.js"))


__all__ = ["CSP", "html"]
