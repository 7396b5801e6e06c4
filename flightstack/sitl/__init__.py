"""The SITL harness: a full simulated flight with every part in its own process, talking over loopback.

- :mod:`~flightstack.sitl.harness`: :func:`run_sitl`, one flight (the processes, the faults, the phase lines);
- :mod:`~flightstack.sitl.processes`: the child processes (:class:`Child`), their environment, free ports;
- :mod:`~flightstack.sitl.relay`: the MAVLink relay that injects link faults, and the pilot's ground station;
- :mod:`~flightstack.sitl.hub`: the Zenoh session the processes join (:class:`BusHub`);
- :mod:`~flightstack.sitl.faults`: the fault mini-language (``KIND@T[:ARG]``);
- :mod:`~flightstack.sitl.phases`: where a flight is, from the onboard's status;
- :mod:`~flightstack.sitl.onboard_config`: the deployed onboard config with SITL's overrides;
- :mod:`~flightstack.sitl.result`: :class:`SitlResult`, the verdict (by :mod:`sim.judge`), the flight folder;
- :mod:`~flightstack.sitl.batch`: many seeds in a row; :mod:`~flightstack.sitl.fleet`: two vehicles.

The command line is ``flightstack sitl`` (:mod:`flightstack.commands.sitl`).
"""

from flightstack.sitl.faults import Fault, parse_fault
from flightstack.sitl.harness import run_sitl
from flightstack.sitl.result import SitlResult, SitlVerdict

__all__ = ["Fault", "SitlResult", "SitlVerdict", "parse_fault", "run_sitl"]
