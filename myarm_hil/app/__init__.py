"""The parts that face the outside world: Zenoh telemetry, the service and its monitor, the
Rerun views and the PNG figures. They read the run's records (:mod:`myarm_hil.supervisor.records`);
only the service runs a :class:`~myarm_hil.supervisor.loop.Supervisor` itself.
"""
