"""Register the closed-loop laws with the controller registry."""

from toolkit.controllers import register
from toolkit.controllers.energy_blf import make_energy, make_proposed
from toolkit.controllers.lqr import make_lqr
from toolkit.controllers.nmpc import make_nmpc
from toolkit.controllers.pid import make_pid

register("proposed", make_proposed)
register("energy", make_energy)
register("pid", make_pid)
register("lqr", make_lqr)
register("nmpc", make_nmpc)
