"""The Jinja2 environment of the pages, with the filters the templates use."""

from __future__ import annotations

from datetime import UTC, datetime
from functools import cache
from pathlib import Path

from jinja2 import Environment, FileSystemLoader, select_autoescape

HERE = Path(__file__).resolve().parent
CSRF_SLOT = "__sw_csrf_slot__"  # cached fragments carry this; the page (or app.js) puts the session's value in


def age(t: datetime | None, now: datetime | None = None) -> str:
    """'3 min ago' style age of a time (or 'never')."""
    if t is None:
        return "never"
    s = ((now or datetime.now(UTC)) - t).total_seconds()
    if s < 0:
        return "in the future"
    if s < 90:
        return f"{s:.0f} s ago"
    if s < 5400:
        return f"{s / 60:.0f} min ago"
    if s < 172_800:
        return f"{s / 3600:.1f} h ago"
    return f"{s / 86400:.1f} days ago"


def utc(t: datetime | None) -> str:
    """A time as 'YYYY-MM-DD HH:MM:SS UTC'."""
    return "-" if t is None else t.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def num(v: float | None, fmt: str = ".3f", unit: str = "") -> str:
    """A number with its unit, '-' for none."""
    if v is None:
        return "-"
    return f"{v:{fmt}}" + (f" {unit}" if unit else "")


def slug(text: str) -> str:
    """An HTML id made of a text's letters and digits (other characters become '-')."""
    return "".join(c if c.isalnum() else "-" for c in text)


@cache
def environment() -> Environment:
    """The templates under server/web/templates, autoescaped."""
    env = Environment(loader=FileSystemLoader(HERE / "templates"), autoescape=select_autoescape(["html"]),
                      trim_blocks=True, lstrip_blocks=True)
    env.filters.update(age=age, utc=utc, num=num, slug=slug)
    env.globals["csrf_slot"] = CSRF_SLOT
    return env


def render(name: str, **values: object) -> str:
    """Render a template."""
    return environment().get_template(name).render(**values)
