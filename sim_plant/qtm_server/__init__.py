"""The emulated QTM real-time server (see :mod:`sim_plant.qtm_server.server`)."""

from sim_plant.qtm_server.server import QtmServer, qtm_from_world

__all__ = ["QtmServer", "qtm_from_world"]
