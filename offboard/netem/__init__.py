"""A UDP fault-injection proxy ("netem" in user space): loss, delay, jitter, duplication, reordering, corruption
and timed partitions between two UDP endpoints, seeded and bounded in time.

Its job: the impairment model (offboard.netem.model) and the proxy that applies it (offboard.netem.proxy).
May import: offboard.errors. Imported by: offboard.commands (netem, demo), offboard.montecarlo (flights through it).
"""

from offboard.netem.proxy import Impairment, ProxyThread, UdpProxy

__all__ = ["Impairment", "ProxyThread", "UdpProxy"]
