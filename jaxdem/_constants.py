"""Physical constants, in SI units (the modules that need them import them from here)."""

G_SI = 6.674e-11  # m^3 kg^-1 s^-2, Newton's constant (CODATA 2018: 6.67430e-11)
