"""mapgpt-local: MapGPT vision-and-language navigation with local models."""

__version__ = "0.1.0"
