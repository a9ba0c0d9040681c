"""The simulated world: emulated Sphero BOLTs that spherov2 drives, moving in an arena.

- :mod:`sim.world.packets`: Sphero API v2 packets (framing, escapes, checksum).
- :mod:`sim.world.bolt`: one BOLT's firmware side: commands in, responses and state out.
- :mod:`sim.world.physics`: heading slew, speed lag, disc and wall collisions (pure numpy).
- :mod:`sim.world.server`: the world process (spherov2's TCP relay protocol, clock, control).
- :mod:`sim.world.protocol`, :mod:`sim.world.client`: its control and pose messages.
"""
