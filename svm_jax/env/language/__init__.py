"""Task language: instructions, paraphrases, descriptions and a parser for task specs.

Everything here is host-side Python over the vocabulary of ``svm_jax.env.spec``.

Instructions
    ``instruction(spec, scene, style, rng)`` renders a ``TaskSpec`` or ``ChainSpec``.
    ``style="canonical"`` is one fixed sentence per spec::

        place_offset   place the red cube 5 cm to the left of the blue plate
        stack          stack the red cube on the blue cube
        inside         put the green can inside the white bowl
        push           push the yellow cube toward the red mug
        order_by_size  line up the red cube, the blue cube and the green cube
                       in ascending order of size from left to right
        chain          <task 1>, then <task 2>, then ... (5-10 tasks)

    Objects are named by ``refer``: "the <colour> <shape>", with the size word
    put in front ("the small red cube") only when colour and shape alone do not
    pick out one object of the scene. Distances are rendered as integer cm.

Paraphrases
    ``style="train"`` draws every slot (template, verb, preposition, relation,
    distance form, colour, shape, size, order phrase, chain joiner) uniformly
    from the canonical choice plus the *train* synonyms of the tables below;
    ``style="heldout"`` draws only from the *held-out* synonyms and templates,
    which never occur in canonical or train text (``tests/test_language.py``
    checks this). Every table is a ``Synonyms(canonical, train, heldout)``:

    ===============  ==================================  =================================
    slot             train (besides the canonical word)  held-out
    ===============  ==================================  =================================
    colours          red->crimson, green->emerald,       scarlet, lime, azure, lemon,
                     blue->navy, yellow->golden,         snowy, ebony, lilac, tangerine,
                     white->ivory, black->dark,          salmon, teal
                     purple->violet, orange->amber,
                     pink->rose, cyan->turquoise
    shapes           cube->block/box, can->tin,          cuboid/die, canister, tumbler,
                     mug->cup, plate->dish, bowl->basin, platter, vessel, ladle, ingot,
                     spoon->teaspoon, brick->slab,       jar, orb
                     bottle->flask, ball->sphere
    sizes            small->little, medium->middle,      tiny, midsize, huge
                     large->big
    relations        to the left side of / left of,      on the left of / on the left hand
                     (same for right), in back of /      side of, on the far side of /
                     to the rear of, to the front of /   beyond, on the near side of /
                     nearer to the robot than            before
    distances        "5 centimeters"                     "five centimetres", "5 centimetres",
                                                         "five cm"
    verbs            place->put/set/move, stack->put/    position/relocate, balance/rest,
                     place/set/pile, put->place/drop/    deposit/stow, nudge/scoot,
                     set, push->slide/shove, line up->   rank/organize
                     arrange/put/sort
    chain joiners    ", and then ", ", after that "      ", next ", ", afterwards ",
                                                         ", subsequently "
    ===============  ==================================  =================================

    The template sets (``FAMILY_LANGUAGE``) add reordered clauses in train
    ("5 cm to the left of the blue plate, place the red cube", "on top of the
    blue cube, stack the red cube") and new frames in held-out ("grab the red
    cube and set it ...", "the red cube should end up ...", "using the blue
    cube as the base, ...", "without lifting it, ...", "... by size, smallest
    first"). order_by_size over every cube of the scene may also be said
    generically: "put the blocks in ascending order" (train), "rank the
    cuboids by size, smallest first" (held-out). Paraphrases may drop the
    colour of an object whose shape is unique in the scene ("the bowl") or add
    a size that is not needed. All text is lower case without a final period.
    Paraphrasing is deterministic given ``rng`` (``random.Random`` or a numpy
    ``Generator``); ``rng=None`` means ``random.Random(0)``.

Parsing
    ``parse(text, scene)`` inverts all three styles (case, hyphens, extra
    spaces and a final period are forgiven) and raises ``LanguageError`` naming
    the problem: an unknown colour, shape, relation, verb or distance word, an
    object the scene lacks ("no purple cube in the scene"), an ambiguous one,
    or the quoted instruction when nothing fits.

Descriptions
    ``description(spec, scene, outcome)`` is the past-tense target text of the
    trajectory summarizer ("moved the red cube 5 cm to the left of the blue
    plate", "stacked the red cube on the blue cube"); ``describe_motion``
    describes a trajectory that did something else from its symbolic primitives
    (``MOTION_PRIMITIVES``): "picked up the red cube and dropped it", "moved
    left then stopped".

Sampling and the tokenizer corpus
    ``sample_spec`` / ``sample_chain`` draw specs that ``spec.validate`` accepts
    (chains stay feasible step by step); ``corpus`` lists every word the
    tokenizer must know (a few thousand strings).
"""

from svm_jax.env.language.corpus_text import corpus
from svm_jax.env.language.generate import (
    MOTION_PRIMITIVES,
    describe_motion,
    description,
    instruction,
    refer,
)
from svm_jax.env.language.parser import parse
from svm_jax.env.language.sampler import sample_chain, sample_spec
from svm_jax.env.language.vocabulary import (
    CHAIN_JOINERS,
    CHAIN_OPENERS,
    COLOR_WORDS,
    CUBE_PLURALS,
    DISTANCE_FORMS,
    FAMILY_LANGUAGE,
    NUMBER_WORDS,
    ORDER_WORDS,
    RELATION_WORDS,
    SHAPE_WORDS,
    SIZE_WORDS,
    STYLES,
    FamilyLanguage,
    LanguageError,
    Synonyms,
    synonym_tables,
)

__all__ = [
    "CHAIN_JOINERS",
    "CHAIN_OPENERS",
    "COLOR_WORDS",
    "CUBE_PLURALS",
    "DISTANCE_FORMS",
    "FAMILY_LANGUAGE",
    "MOTION_PRIMITIVES",
    "NUMBER_WORDS",
    "ORDER_WORDS",
    "RELATION_WORDS",
    "SHAPE_WORDS",
    "SIZE_WORDS",
    "STYLES",
    "FamilyLanguage",
    "LanguageError",
    "Synonyms",
    "corpus",
    "describe_motion",
    "description",
    "instruction",
    "parse",
    "refer",
    "sample_chain",
    "sample_spec",
    "synonym_tables",
]
