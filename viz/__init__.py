"""The interactive browser viewer of the trajectory tree (``jax-acc view``), built on viser.

``viz.scene``: what is drawn for a filter output (pure numpy, tested without a browser);
``viz.playback``: closed-loop and sweep recordings for the timeline; ``viz.app``: the viser
server wiring controls, scene and panels to the jitted filter.
"""


def main(*args, **kwargs) -> int:
  """Starts the viewer and serves until interrupted (``viz.app.main``)."""
  from viz.app import main as app_main
  return app_main(*args, **kwargs)
