"""The emulated QTM real-time server: the plant's head body as Qualisys QTM would stream it.

TCP (little-endian protocol), several clients at once, each with its own StreamFrames settings,
over its TCP connection or to a UDP port (loopback, or an address the sim config allows). The
simulator drives it: ``publish(t, pose)`` is one capture frame at simulated time t; the server has
no frame clock of its own, so it runs in lockstep on a simulated clock as well as in real time.
Noise and dropouts come from :mod:`sim_plant.mocap_noise`, latency from the scenario's
``sim.mocap``: a run is reproducible. Remote control drives the emulated measurement of
:mod:`sim_plant.qtm_measurement`; as QTM, a new measurement (New, a capture start, RT from file)
numbers frames afresh: the next frame captured is frame 1 at timestamp 0.

The parts, one job each: ``admission`` (the listener, connection cap, eviction, timeouts and
command rate per client), ``commands`` (the RT commands parsed and answered), ``control``
(TakeControl and the measurement's commands, their events), ``capture`` (frames: numbering,
noise, latency, QTM's frame and units), ``streaming`` (frames to clients), ``udp`` (the UDP
stream's socket and allowed hosts), ``discovery`` (the UDP discovery responder) and ``server``
(:class:`QtmServer`, composing them). All log as ``sim_plant.qtm_server``.
"""

from sim_plant.qtm_server.capture import qtm_from_world
from sim_plant.qtm_server.server import QtmServer

__all__ = ["QtmServer", "qtm_from_world"]
