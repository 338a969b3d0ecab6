"""What the agent perceives toward each neighbour: object lists, captions, images."""

from .views import ImageStore, ObjectIndex, CaptionStore, Observer, ViewDescription, count_objects

__all__ = ["CaptionStore", "ImageStore", "ObjectIndex", "Observer", "ViewDescription", "count_objects"]
