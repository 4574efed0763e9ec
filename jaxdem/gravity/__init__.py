"""Gravity: the ``Gravity`` configuration and direct sums (``field``), the tree
solver (``tree``) and point masses in a free-falling frame (``tidal``).
"""
