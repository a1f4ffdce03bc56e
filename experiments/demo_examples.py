"""Are the demo's example prompts drawn and captioned right? (README, "The demo"; docs/shapes.md)

    python experiments/demo_examples.py [--checkpoint checkpoints/tiny/bimodal] [--candidates 4] \
        [--temperature 0.3] [--json PATH]

Runs each of ``gats_mm.demo.EXAMPLES`` through the loop the page runs, at the page's defaults
(8 MaskGIT iterations, the default guidance, seed 0, one sample, chosen among the default number
of candidates sampled at the default temperature; ``--candidates`` and ``--temperature`` change
the last two, e.g. to a figure's settings of before): the model draws the prompt, captions its
drawing, and the caption is compared with the prompt as parsed scenes. The scene detector also
reads the drawing, so that a miss can be told apart: drawn wrong, or drawn right and captioned
wrong. Prints one row per example; ``--json`` writes them too.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gats_mm.demo import EXAMPLES, example_label
from gats_mm.inference.loop import Loop, compare
from gats_mm.inference.text_to_image import DEFAULT_CANDIDATES, DEFAULT_TEMPERATURE
from gats_mm.paths import DEFAULT_BIMODAL, DEFAULT_VQ
from gats_mm.world.detector import detect
from gats_mm.world.language import read


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_BIMODAL)
    parser.add_argument("--candidates", type=int, default=DEFAULT_CANDIDATES)
    parser.add_argument("--temperature", type=float, default=DEFAULT_TEMPERATURE)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    loop = Loop.from_pretrained(args.checkpoint, DEFAULT_VQ, device="cpu")
    rows = []
    for prompt in EXAMPLES:
        *_, (_, images) = loop.generate(prompt, candidates=args.candidates, temperature=args.temperature)
        caption = loop.caption(images)[0]
        drawn = detect(images[0]).summary() == read(prompt)  # the prompt's blocks, and no other
        rows.append(
            {
                "example": example_label(prompt),
                "drawn_right": drawn,
                "caption": caption.text,
                "caption_parses": caption.parses,
                "loop_closes": bool(compare(prompt, caption.text).matches),
            }
        )
        print(f"{'drawn' if drawn else 'DRAWN WRONG':11} {'closes' if rows[-1]['loop_closes'] else 'OPEN  '} "
              f"{prompt} -> {caption.text}")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
