"""The built-in simulated studio (SPEC §2 ``lumocap simulate``, ``sim:`` sources).

Modules: :mod:`~common.sim.rig` (default camera rigs), :mod:`~common.sim.actors`
(ground-truth motions and body capsules), :mod:`~common.sim.occlusion`,
:mod:`~common.sim.render` (camera frames), :mod:`~common.sim.session`
(``simulate``: sessions with ``ground_truth/``), :mod:`~common.sim.frames`
(``SimFrameSource`` for capture nodes), :mod:`~common.sim.cli`,
:mod:`~common.sim.bench`.  See docs/simulator.md.
"""
