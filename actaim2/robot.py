"""The arm's geometry that the samplers and the primitive share (plain numbers: no simulator import)."""

#: World position of the Panda's shoulder, joint 2 above its base at the origin (metres).
SHOULDER = (0.0, 0.0, 0.333)
#: How far from the :data:`SHOULDER` the samplers of the collection loop place key poses (metres): the
#: Panda's 855 mm maximum reach (Franka Emika's datasheet), rounded down.
REACH = 0.85
