"""Neighbour lists: the configuration, cell and brute-force search, the jax-md
backend, and the remap of contact history across rebuilds.
"""
