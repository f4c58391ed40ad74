"""Language instructions: a few paraphrases per task group; each episode gets one, by seed."""

from __future__ import annotations

from physmani_ms.experts import task_name

PARAPHRASES: dict[str, tuple[str, ...]] = {
    "PickCube": ("pick up the red cube on the moving sled", "grab the red cube and lift it",
                 "lift the red block off the sliding platform"),
    "PushButton": ("press the red button on the moving box", "push down the red button",
                   "hit the button on the sliding box"),
    "DropHoop": ("drop the ball into the moving hoop", "put the ball through the basketball hoop",
                 "score the ball in the moving basket"),
    "DepositRubbish": ("throw the paper rubbish into the moving bin", "put the rubbish in the bin",
                       "deposit the crumpled paper into the sliding bin"),
    "BeatBuzz": ("thread the wand along the rotating wire without touching it",
                 "beat the buzz on the turning wire", "slide the loop along the wire to the post"),
    "InsertPeg": ("put the ring onto the rotating peg", "insert the peg into the ring",
                  "slide the ring over the spinning peg"),
    "PlaceCup": ("hang the cup on the red branch of the rotating mug tree",
                 "place the cup on the red branch", "put the mug on the turning rack's red branch"),
    "RemoveCup": ("take the cup off the rotating mug tree and stand it on the table",
                  "remove the cup from the rack", "unhang the mug and put it upright on the table"),
}


def instruction_for(env_id: str, seed: int) -> str:
    """The instruction of the episode ``seed`` of ``env_id``: paraphrase ``seed mod n``."""
    options = PARAPHRASES[task_name(env_id)]
    return options[seed % len(options)]
