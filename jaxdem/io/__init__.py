"""Files: snapshot folders (``files``), checkpoints (``checkpoint``) and the
output writers of a run (``output``).
"""
