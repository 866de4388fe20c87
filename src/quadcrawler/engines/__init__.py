"""The engines: simulated machines behind one protocol.

* ``interface.py``: what every engine implements
  (:class:`~quadcrawler.engines.interface.Engine`: ``reset``, ``write`` a command,
  ``advance`` one period, ``read`` the sensor samples, ``truth`` for scoring), the
  command and truth records, and :func:`~quadcrawler.engines.interface.open_engine`,
  the one place that picks an engine by name;
* ``result.py``: :class:`~quadcrawler.engines.result.SimulationResult`, the open-loop run
  both engines return;
* ``kinematic/``: the paper's model integrated (the simulator of ``simulate``, its
  NumPy reference, the stepped engine of the closed loop);
* ``mujoco/``: the independent multibody plant (MJCF model, ground, track-soil
  shear contact, oil drive, open- and closed-loop runs, rendering).

A new engine is one module tree beside these two that implements the protocol of
``interface.py`` and is named in its factory.
"""
