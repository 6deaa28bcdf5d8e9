"""The studio's panels, one module each, built per browser tab by
:class:`~grim_studio.panels.session.ClientSession`."""
