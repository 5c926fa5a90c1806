"""Hydra search-path plugin: every bevmtl command also finds ``pkg://bev_semseg.conf``.

Hydra imports the modules of the ``hydra_plugins`` namespace package at start-up and calls every
``SearchPathPlugin``; appending (not prepending) keeps bevmtl's own configs first, so this
package only adds options (``task=bev_semseg``, ``experiment=three_tasks``) and never shadows
one of bevmtl's.
"""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class BEVSemSegSearchPathPlugin(SearchPathPlugin):
    """Appends ``pkg://bev_semseg.conf`` to Hydra's config search path."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="bev-semseg", path="pkg://bev_semseg.conf")
