"""The simulator's twins of the two microscopes: the vendors' interfaces answered by the simulated STM.

* :mod:`~atomlib.sim.twins.createc_com`: a fake STMAFM COM object (:class:`FakeCreatecCOM`);
* :mod:`~atomlib.sim.twins.nanonis_core` / :mod:`~atomlib.sim.twins.nanonis_server`: the emulated Nanonis
  software and a loopback TCP server around it, with fault injection;
* :mod:`~atomlib.sim.twins.dryrun`: dry-run transports that log every command and send none.

They speak the wire formats of :mod:`atomlib.drivers.createc_dat` and :mod:`atomlib.drivers.nanonis_wire`
and never import the drivers themselves, which in turn never learn they talk to a twin. So
``AtomManipulationEnv(backend=<driver on a twin>)`` runs the same physics as the simulator itself, through the
real driver code. :mod:`atomlib.backends` composes driver and twin.
"""
