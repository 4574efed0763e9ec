"""jaxdem: a differentiable, vectorized discrete element method in JAX.

Soft-sphere DEM (spring-dashpot normal force, tangential spring with static
friction, rolling and twisting resistance), walls and uniform gravity; the
whole step is one pure, jit-compiled function.
"""

from ._contact import ContactHistory as ContactHistory
from ._contact import ContactModel as ContactModel
from ._errors import JaxdemWarning as JaxdemWarning
from ._errors import OverlapError as OverlapError
from ._errors import OverlapWarning as OverlapWarning
from ._errors import SimulationError as SimulationError
from ._integrate import step as step
from ._material import Material as Material
from ._material import contact_duration as contact_duration
from ._material import damping_coefficient as damping_coefficient
from ._neighbors import NeighborConfig as NeighborConfig
from ._neighbors import NeighborList as NeighborList
from ._simulation import Simulation as Simulation
from ._simulation import make_state as make_state
from ._state import State as State
from ._system import Params as Params
from ._system import System as System
from ._walls import Walls as Walls
from ._walls import box as box
from ._walls import no_walls as no_walls
from ._walls import plane as plane

__version__ = "0.1.0"
