"""Parrot AR.Drone 2.0 without ROS: navdata (UDP 5554), AT commands (UDP 5556), PaVE/H.264 video (TCP 5555).

Modules: :mod:`.navdata` (decoder/encoder, SI/FLU conversion), :mod:`.at` (AT command encoder/parser),
:mod:`.pave` (PaVE de-framing, H.264 decoding), :mod:`.driver` (:class:`ArdroneDriver`), :mod:`.fake`
(the ``fake-drone`` loopback peer).
"""

from __future__ import annotations
