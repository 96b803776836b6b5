"""Instruction sentences for the 34 play-table tasks: several paraphrases per task for training
(our own wording, in the spirit of CALVIN's new_playtable.yaml) and one held-out sentence per
task used only at evaluation (CALVIN's new_playtable_validation.yaml sentences where
docs/calvin.md, "Validation sentences" quotes them, otherwise our wording in their style). No
sentence is in both sets."""

from __future__ import annotations

_COLORS = ("red", "blue", "pink")


def _block_train(c: str) -> dict[str, tuple[str, ...]]:
    """Training paraphrases of the 8 block tasks of one colour, plus its 3 lifts."""
    return {
        f"rotate_{c}_block_right": (f"rotate the {c} block to the right", f"turn the {c} block clockwise",
                                    f"grasp the {c} block and turn it right", f"twist the {c} block rightwards"),
        f"rotate_{c}_block_left": (f"rotate the {c} block to the left", f"turn the {c} block counterclockwise",
                                   f"grasp the {c} block and turn it left", f"twist the {c} block leftwards"),
        f"push_{c}_block_right": (f"push the {c} block to the right", f"slide the {c} block right",
                                  f"nudge the {c} block towards the right", f"move the {c} block right by pushing it"),
        f"push_{c}_block_left": (f"push the {c} block to the left", f"slide the {c} block left",
                                 f"nudge the {c} block towards the left", f"move the {c} block left by pushing it"),
        f"lift_{c}_block_table": (f"lift the {c} block from the table", f"pick up the {c} block",
                                  f"grab the {c} block and raise it", f"take the {c} block off the table"),
        f"lift_{c}_block_slider": (f"lift the {c} block from the cabinet", f"pick up the {c} block in the sliding cabinet",
                                   f"grab the {c} block out of the cabinet", f"take the {c} block from the shelf"),
        f"lift_{c}_block_drawer": (f"lift the {c} block from the drawer", f"pick up the {c} block in the drawer",
                                   f"grab the {c} block out of the drawer", f"take the {c} block out of the drawer"),
    }


def _block_val(c: str) -> dict[str, str]:
    """Held-out sentences of one colour's block tasks (CALVIN's validation wording)."""
    return {
        f"rotate_{c}_block_right": f"take the {c} block and rotate it to the right",
        f"rotate_{c}_block_left": f"take the {c} block and rotate it to the left",
        f"push_{c}_block_right": f"go push the {c} block right",
        f"push_{c}_block_left": f"go push the {c} block left",
        f"lift_{c}_block_table": f"grasp and lift the {c} block",
        f"lift_{c}_block_slider": f"lift the {c} block from the sliding cabinet",
        f"lift_{c}_block_drawer": f"Take the {c} block from the drawer",
    }

TRAIN_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "open_drawer": ("open the drawer", "pull the drawer open", "grab the drawer handle and pull it out",
                    "slide the drawer out toward you"),
    "close_drawer": ("close the drawer", "push the drawer shut", "push the drawer handle back in",
                     "slide the drawer closed"),
    "move_slider_left": ("move the slider to the left", "push the sliding door to the left",
                         "slide the door of the cabinet left", "shift the sliding door leftwards"),
    "move_slider_right": ("move the slider to the right", "push the sliding door to the right",
                          "slide the door of the cabinet right", "shift the sliding door rightwards"),
    "turn_on_led": ("turn on the led", "press the button to switch the led on", "push the button so the led lights up",
                    "light up the green led"),
    "turn_off_led": ("turn off the led", "press the button to switch the led off", "push the button so the led goes dark",
                     "make the green led go out"),
    "turn_on_lightbulb": ("turn on the light bulb", "move the switch to turn the light bulb on",
                          "push the switch so the yellow light bulb lights up", "switch the light bulb on"),
    "turn_off_lightbulb": ("turn off the light bulb", "move the switch to turn the light bulb off",
                           "push the switch back so the light bulb goes dark", "switch the light bulb off"),
    **{k: v for c in _COLORS for k, v in _block_train(c).items()},
    "place_in_slider": ("put the block in the sliding cabinet", "place the grasped block in the cabinet",
                        "set the block down inside the cabinet", "store the block on the cabinet shelf"),
    "place_in_drawer": ("put the block in the drawer", "place the grasped block in the drawer",
                        "drop the block into the drawer", "set the block down inside the drawer"),
    "push_into_drawer": ("push the block into the drawer", "slide the block off the table into the drawer",
                         "shove the block over the edge into the drawer", "push the block so it drops into the drawer"),
    "stack_block": ("stack the block on top of the other block", "put the block on the other one",
                    "place the grasped block on top of a block", "build a tower of two blocks"),
    "unstack_block": ("take the top block off the stack", "unstack the blocks", "lift the block off the other block",
                      "remove the block from the top of the tower"),
}

VAL_INSTRUCTIONS: dict[str, str] = {
    "open_drawer": "pull the handle to open the drawer",
    "close_drawer": "push the handle to close the drawer",
    "move_slider_left": "push the sliding door to the left side",
    "move_slider_right": "push the sliding door to the right side",
    "turn_on_led": "press the button to turn on the led light",
    "turn_off_led": "press the button to turn off the led light",
    "turn_on_lightbulb": "use the switch to turn on the light bulb",
    "turn_off_lightbulb": "use the switch to turn off the light bulb",
    **{k: v for c in _COLORS for k, v in _block_val(c).items()},
    "place_in_slider": "store the grasped block in the sliding cabinet",
    "place_in_drawer": "store the grasped block in the drawer",
    "push_into_drawer": "slide the block that it falls into the drawer",
    "stack_block": "stack the grasped block",
    "unstack_block": "remove the stacked block",
}
