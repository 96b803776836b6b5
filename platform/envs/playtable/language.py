"""Instruction sentences for the articulated tasks (our own wording, in the spirit of CALVIN's
new_playtable.yaml for training and new_playtable_validation.yaml for held-out evaluation)."""

from __future__ import annotations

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
}
