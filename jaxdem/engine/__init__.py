"""The engine: ``State``, ``System`` and ``Params``, force assembly, the step,
the compiled chunk loop with its checks, ``Simulation`` and ``Ensemble``.
"""
