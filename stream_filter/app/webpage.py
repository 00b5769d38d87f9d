"""The operator page's static files (``stream_filter/app/web/``), shipped inside the package: no CDN, no build
step. Read once at start-up and served from memory with a strict Content-Security-Policy (the page loads
nothing but itself and talks to nothing but this service)."""

from __future__ import annotations

from importlib import resources

__all__ = ["StaticFiles", "SECURITY_HEADERS"]

TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; connect-src 'self'; img-src 'self' data:; "
                               "style-src 'self'; script-src 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


class StaticFiles:
    """``name -> (content type, bytes)`` for every file of the page."""

    def __init__(self, package: str = "stream_filter.app", folder: str = "web") -> None:
        self.files: dict[str, tuple[str, bytes]] = {}
        root = resources.files(package).joinpath(folder)
        for item in root.iterdir():
            suffix = "." + item.name.rsplit(".", 1)[-1] if "." in item.name else ""
            if item.is_file() and suffix in TYPES:
                self.files[item.name] = (TYPES[suffix], item.read_bytes())

    def get(self, name: str) -> tuple[str, bytes] | None:
        return self.files.get(name)
