"""The variants of `python -m msdc_ext ablation`'s studies: each one's name, its label in the table
and the TrainConfig fields it changes in the study's recipe. Kept apart from the training code so
that the command line can list them without loading it."""
from .paper import TABLE_1_VARIANTS

__all__ = ["DATA_VARIANTS", "STUDIES"]


def _generator(**options):
    """A variant that sets generator options on top of the recipe's own."""
    return lambda base: {"synthetic": {**base.synthetic, **options}}


# the data study: a variant's name -> its label and the TrainConfig fields it changes in the
# study's recipe (a function of the recipe's TrainConfig)
DATA_VARIANTS = {
    "all": ("all changes", lambda base: {}),
    "no_natural_textures": ("without natural-image textures", _generator(natural_texture_prob=0.0)),
    "no_flat_repetitive": ("without untextured and repetitive surfaces",
                           _generator(flat_texture_prob=0.0, repetitive_texture_prob=0.0)),
    "no_view_effects": ("without highlights, shading, gain, blur and noise that differ between the views",
                        _generator(photometric=False)),
    "no_thin": ("without thin bars and lattices", _generator(thin_prob=0.0)),
    "no_colour_jitter": ("without colour jitter", lambda base: {"photometric": False}),
    "no_eraser": ("without eraser patches", lambda base: {"eraser_prob": 0.0}),
    "no_vertical_shift": ("without vertical misalignment", lambda base: {"vertical_shift": 0.0}),
    # seed + 1 would train on the held-out pairs, which are rendered from seed + 1's first seeds
    "all_other_seed": ("all changes, another seed", lambda base: {"seed": base.seed + 2}),
}


def _architecture_variant(features, matching):
    return lambda base: {"features": features, "matching": matching}


# a study's name -> {variant name: (label, the fields it changes)}, in the table's order
STUDIES = {
    "architecture": {name: (label, _architecture_variant(features, matching))
                     for name, (features, matching, label) in TABLE_1_VARIANTS.items()},
    "data": DATA_VARIANTS,
}
