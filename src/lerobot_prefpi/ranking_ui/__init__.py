"""People rank rollouts: a local web page (``--preference.type=web``, ``lerobot-prefpi-rank DIR``)
and a terminal fallback (``--preference.type=terminal``). See docs/ranking.md.

Importing this package is cheap; the server and video encoding load when a source is built.
"""
