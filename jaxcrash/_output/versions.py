"""The versions of the packages that change results, for the records a run writes."""

from __future__ import annotations

RESULT_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "numpy")


def versions(*extra: str) -> dict[str, str | None]:
    """{package: installed version} of jaxcrash, `RESULT_PACKAGES` and `extra` (None for one
    that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    found: dict[str, str | None] = {}
    for package in ("jaxcrash", *RESULT_PACKAGES, *extra):
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            found[package] = None
    return found
