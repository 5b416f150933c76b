"""The emulated QTM real-time server (see :mod:`sim_plant.qtm_server.server`)."""

from sim_plant.qtm_server.capture import qtm_from_world
from sim_plant.qtm_server.server import QtmServer

__all__ = ["QtmServer", "qtm_from_world"]
