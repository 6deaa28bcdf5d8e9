"""The studio's panels, one module each, built per browser tab by
:class:`~grim_studio.panels.session.ClientSession` from its ``TABS`` list.

:mod:`~grim_studio.panels.base` is what they build on (the ``Panel`` hooks, the ``Services``
interface, shared helpers); :mod:`~grim_studio.panels.services` and
:mod:`~grim_studio.panels.memory_view` are the tab's shared services. No panel imports another.
"""
