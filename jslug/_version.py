"""The one source of jslug's version (read by pyproject.toml and ``jslug.__version__``)."""
__version__ = "0.2.0"
