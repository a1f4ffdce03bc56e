"""Running the models: images -> captions, prompts -> images, and the text -> image -> caption
loop a front end (the demo) drives. :class:`TextToImage` and :class:`Captioner` (``pipelines``)
are the shortest way in."""

from gats_mm.inference.pipelines import Captioner, TextToImage

__all__ = ["Captioner", "TextToImage"]
