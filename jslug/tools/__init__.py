"""Maintenance tools shipped with jslug (``python -m jslug.tools.notebooks``)."""
