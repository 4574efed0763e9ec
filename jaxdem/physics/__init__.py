"""The model's physics: vectors, materials, the contact law, walls, rigid rotation and aggregates.

Pure functions of arrays; nothing here knows about neighbour lists, gravity or
the step. ``jaxdem`` re-exports the public names; import them from there.
"""
