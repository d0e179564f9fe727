"""kix_registry: the SDK that kix and every skill plugin are written against."""

__version__ = "0.1.0"
