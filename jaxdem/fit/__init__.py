"""Fitting parameters: gradient calibration (``calibrate``), the measurement
cases (``cases``) and the parameter helper (``parameters``).
"""
