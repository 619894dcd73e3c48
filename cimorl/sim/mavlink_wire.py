"""pymavlink as every cimorl MAVLink peer uses it: MAVLink 2 framing, the common dialect.

pymavlink chooses the framing from the ``MAVLINK20`` environment variable each time it loads a
dialect, which :func:`connect` does for every connection. So the variable is set there, when a
link is opened, and importing :mod:`cimorl.envs` or :mod:`cimorl.sim` leaves the process
environment alone.
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["connect", "mavutil"]


def mavutil() -> Any:
    """pymavlink's ``mavutil``, or an error that says how to install it (the ``mavlink`` extra)."""
    try:
        from pymavlink import mavutil as module
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            "MAVLink needs pymavlink: pip install -c constraints.txt -e '.[mavlink]' "
            "(or pip install 'cimorl[mavlink]')"
        ) from err
    return module


def connect(address: str, **kwargs: Any) -> Any:
    """``mavutil.mavlink_connection(address, dialect="common", **kwargs)`` with MAVLink 2 framing.

    Sets ``MAVLINK20=1`` unless the process already set it: pymavlink reads it when the dialect
    is loaded, here, so the link (and every message built from ``mavutil.mavlink`` afterwards)
    speaks MAVLink 2.
    """
    os.environ.setdefault("MAVLINK20", "1")
    return mavutil().mavlink_connection(address, dialect="common", **kwargs)
