"""Phrasings of each instruction segment kind (at least 12 each); `{room}`, `{obj}`, `{dir}`, `{turn}` slots."""

from __future__ import annotations

TURN = {
    "straight": ("walk straight ahead", "go forward", "head straight on", "move straight ahead", "walk forward",
                 "go straight"),
    "left": ("turn left", "make a left", "take a left turn", "turn to your left", "face left", "go left"),
    "right": ("turn right", "make a right", "take a right turn", "turn to your right", "face right", "go right"),
    "around": ("turn around", "turn back", "spin around", "do a u-turn", "face the other way", "turn all the way around"),
}  # fmt: skip
START = (
    "{turn}",
    "standing in the {room}, {turn}",
    "from the {room}, {turn}",
    "you start in the {room}; {turn}",
    "begin in the {room} and {turn}",
    "{turn} in the {room}",
    "starting in the {room}, {turn}",
    "in the {room}, {turn}",
    "first {turn}",
    "{turn} to begin",
    "start off by facing the way out: {turn}",
    "from where you stand in the {room}, {turn}",
    "to start, {turn}",
)
ENTER = (
    "go through the doorway into the {room}",
    "walk into the {room}",
    "enter the {room}",
    "head into the {room}",
    "step through the door into the {room}",
    "continue into the {room}",
    "pass through the doorway to the {room}",
    "make your way into the {room}",
    "proceed into the {room}",
    "move into the {room}",
    "go into the {room}",
    "walk through the open door into the {room}",
    "cross into the {room}",
)
ENTER_OBJ = (
    "walk into the {room} with the {obj}", "enter the {room} where the {obj} is", "go into the {room}, you will see the {obj}",
    "head into the {room} that has the {obj}", "step into the {room} toward the {obj}", "continue into the {room} with the {obj}",
    "go through the doorway into the {room} with the {obj} in it", "move into the {room} and look for the {obj}",
    "proceed into the {room}, where there is a {obj}", "make your way into the {room} with the {obj}",
    "walk through the door to the {room} containing the {obj}", "enter the {room} and head toward the {obj}",
)  # fmt: skip
PASS = (
    "walk past the {obj}",
    "go past the {obj}",
    "continue past the {obj}",
    "walk by the {obj}",
    "pass the {obj}",
    "move past the {obj}",
    "head past the {obj}",
    "go by the {obj}",
    "keep walking past the {obj}",
    "walk alongside the {obj}",
    "continue by the {obj}",
    "stroll past the {obj}",
)
TURN_AT = (
    "turn {dir}",
    "make a {dir}",
    "take a {dir}",
    "go {dir}",
    "veer {dir}",
    "bear {dir}",
    "hang a {dir}",
    "turn to the {dir}",
    "swing {dir}",
    "head {dir}",
    "make a {dir} turn",
    "curve to the {dir}",
)
TURN_AT_OBJ = (
    "turn {dir} toward the {obj}", "make a {dir} toward the {obj}", "take a {dir} and head for the {obj}",
    "go {dir} toward the {obj}", "veer {dir} to the {obj}", "bear {dir} toward the {obj}", "turn {dir} to face the {obj}",
    "swing {dir} toward the {obj}", "head {dir} to the {obj}", "make a {dir} turn toward the {obj}",
    "turn to the {dir} and walk to the {obj}", "go {dir} in the direction of the {obj}",
)  # fmt: skip
STAIRS_UP = (
    "go up the stairs",
    "climb the stairs",
    "walk up the staircase",
    "take the stairs up",
    "head upstairs",
    "go upstairs",
    "climb up the steps",
    "walk up the steps",
    "ascend the stairs",
    "make your way up the stairs",
    "take the staircase up",
    "go up the flight of stairs",
)
STAIRS_DOWN = (
    "go down the stairs",
    "walk down the staircase",
    "take the stairs down",
    "head downstairs",
    "go downstairs",
    "climb down the steps",
    "walk down the steps",
    "descend the stairs",
    "make your way down the stairs",
    "take the staircase down",
    "go down the flight of stairs",
    "come down the stairs",
)
STOP_OBJ = (
    "stop next to the {obj}",
    "wait by the {obj}",
    "stop beside the {obj}",
    "stand next to the {obj}",
    "halt near the {obj}",
    "stop when you reach the {obj}",
    "wait next to the {obj}",
    "stop in front of the {obj}",
    "your goal is beside the {obj}",
    "finish next to the {obj}",
    "come to a stop by the {obj}",
    "stop close to the {obj}",
)
STOP_DOOR = (
    "stop in the doorway of the {room}",
    "wait in the doorway to the {room}",
    "stand in the door of the {room}",
    "stop at the entrance to the {room}",
    "halt in the doorway leading to the {room}",
    "wait at the {room} door",
    "stop in the doorframe of the {room}",
    "stand in the entrance of the {room}",
    "wait in the door to the {room}",
    "stop right at the doorway of the {room}",
    "come to a stop in the {room} doorway",
    "finish in the doorway of the {room}",
)
STOP_ROOM = (
    "stop in the {room}",
    "wait in the {room}",
    "stop once you are inside the {room}",
    "wait just inside the {room}",
    "stop in the middle of the {room}",
    "stand in the {room}",
    "that is your goal, in the {room}",
    "halt in the {room}",
    "come to a stop in the {room}",
    "finish in the {room}",
    "wait there in the {room}",
    "stop as soon as you are in the {room}",
)
JOINERS = (", then ", ". ", " and ", ". Next, ", ". After that, ", ", and then ", ". Then ", "; ")
KINDS = {
    "start": START, "enter": ENTER, "enter_obj": ENTER_OBJ, "pass": PASS, "turn": TURN_AT, "turn_obj": TURN_AT_OBJ,
    "stairs_up": STAIRS_UP, "stairs_down": STAIRS_DOWN, "stop_obj": STOP_OBJ, "stop_door": STOP_DOOR,
    "stop_room": STOP_ROOM,
}  # fmt: skip
