"""`gimdiff synth`: procedural, textured, multi-part objects with captions, a training set for
the small default text-to-3D model (docs/synth.md).

| module | owns |
|---|---|
| `shapes.py` | primitive surfaces (lathe, sphere, prism, box, tube) with artist-style UV islands |
| `layout.py` | per-part UV layout: equal-area islands, shelf-packed into [0, 1]^2 |
| `palette.py` | named colours, synonyms, natural finishes, the hue-based colour classifier |
| `textures.py` | procedural patterns drawn in numpy (solid, stripes, spots, checks, wood, planks, bricks, mottled) |
| `assemble.py` | a draft of named parts -> normalised, laid out, textured parts; the main-colour check |
| `household.py`, `outdoor.py` | the twelve category generators |
| `categories.py` | the registry, colours and patterns per category, HELD_OUT, `build_object` |
| `captions.py` | captions from templates, synonyms and attributes |
| `writer.py` | GLB bytes (trimesh) and the run's files (atomic) |

Imports numpy only; trimesh and pillow load when a GLB is written.
"""

from gimdiff_cli.synth.categories import CATEGORIES, HELD_OUT, SynthObject, build_object
from gimdiff_cli.synth.writer import glb_bytes, plan, write_dataset

__all__ = ["CATEGORIES", "HELD_OUT", "SynthObject", "build_object", "glb_bytes", "plan", "write_dataset"]
