"""Motor-driver backends behind one narrow interface, chosen by name.

Rule: a backend's module is imported when its name is first looked up in ``BACKENDS``: the CAN
backends bring python-can and cantools (~0.1 s of start-up), which the model backend does not need.
"""
from collections.abc import Iterator, Mapping
from importlib import import_module

from ewbd.drivers import base
from ewbd.drivers import model  # noqa: F401  (registers "sim")
from ewbd.drivers.base import DriverState, MotorDriver, TelemetrySample

#: the backends whose module registers them on import, by name
_ON_IMPORT = {"socketcan": "ewbd.drivers.socketcan", "vcan": "ewbd.drivers.socketcan"}


class Backends(Mapping):
    """Name -> backend class: the registered ones (``base.BACKENDS``) and those imported on lookup."""

    def __getitem__(self, name: str) -> type[MotorDriver]:
        if name not in base.BACKENDS and name in _ON_IMPORT:
            import_module(_ON_IMPORT[name])
        return base.BACKENDS[name]

    def __contains__(self, name: object) -> bool:  # without importing it
        return name in base.BACKENDS or name in _ON_IMPORT

    def __iter__(self) -> Iterator[str]:
        return iter(dict.fromkeys([*base.BACKENDS, *_ON_IMPORT]))

    def __len__(self) -> int:
        return len(set(base.BACKENDS) | set(_ON_IMPORT))


BACKENDS = Backends()

__all__ = ["BACKENDS", "DriverState", "MotorDriver", "TelemetrySample"]
