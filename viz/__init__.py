"""The interactive browser viewer of the trajectory tree (``jax-acc view``), built on viser.

``jax_acc.viz.scene``: what is drawn for a filter output (pure numpy, tested without a browser);
``jax_acc.viz.playback``: closed-loop and sweep recordings for the timeline; ``jax_acc.viz.app``: the viser
server wiring controls, scene and panels to the jitted filter.
"""


def main(*args, **kwargs) -> int:
  """Starts the viewer and serves until interrupted (``jax_acc.viz.app.main``)."""
  from jax_acc.viz.app import main as app_main

  return app_main(*args, **kwargs)
