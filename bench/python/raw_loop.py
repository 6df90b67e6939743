"""The baseline of `segdoom bench actor`: a plain `vizdoom` Python loop.

The thesis game (DESIGN.md section 5): 256x144 (or --width x --height) RGB24,
labels buffer on, HUD on, crosshair off, frame skip 4, 8 bots re-added after every new episode, the
agent respawned when dead, a uniformly random action of the 18-action set, and
`get_state()` read every step (what any agent must do to see the frame). No
mask, no policy, no bus: what segdoom's actor must keep up with.

Prints one JSON line: {"steps": N, "seconds": S, "steps_per_second": R, "episodes": E}.
"""

import argparse
import json
import random
import time

import vizdoom as vzd

GAME_ARGS = ("-host 1 -deathmatch +viz_nocheat 0 +cl_run 1 +name AGENT +colorset 0 "
             "+sv_forcerespawn 1 +sv_respawnprotect 1 +sv_nocrouch 1 +sv_noexit 1")
BUTTONS = ["ATTACK", "MOVE_FORWARD", "MOVE_LEFT", "MOVE_RIGHT", "TURN_RIGHT", "TURN_LEFT"]
# The 18 actions of the thesis in order (DESIGN.md section 5; actor/src/actions.rs).
ACTIONS = [
    [1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 1, 0],
    [0, 0, 0, 1, 0, 0], [0, 0, 0, 1, 0, 1], [0, 0, 0, 1, 1, 0],
    [0, 0, 1, 0, 0, 0], [0, 0, 1, 0, 0, 1], [0, 0, 1, 0, 1, 0],
    [0, 1, 0, 0, 0, 0], [0, 1, 0, 0, 0, 1], [0, 1, 0, 0, 1, 0],
    [0, 1, 0, 1, 0, 0], [0, 1, 0, 1, 0, 1], [0, 1, 0, 1, 1, 0],
    [0, 1, 1, 0, 0, 0], [0, 1, 1, 0, 0, 1], [0, 1, 1, 0, 1, 0],
]


def make_game(args):
    game = vzd.DoomGame()
    game.set_doom_scenario_path(args.wad)
    game.set_doom_map(args.map)
    resolution = f"RES_{args.width}X{args.height}"
    if not hasattr(vzd.ScreenResolution, resolution):
        raise SystemExit(f"ViZDoom has no {args.width}x{args.height} resolution (see vizdoom.ScreenResolution)")
    game.set_screen_resolution(getattr(vzd.ScreenResolution, resolution))
    game.set_screen_format(vzd.ScreenFormat.RGB24)
    game.set_labels_buffer_enabled(True)
    game.set_render_hud(True)
    game.set_render_crosshair(False)
    game.set_render_weapon(True)
    game.set_render_decals(False)
    game.set_render_particles(False)
    game.set_window_visible(False)
    game.set_episode_timeout(args.timeout)
    for b in BUTTONS:
        game.add_available_button(getattr(vzd.Button, b))
    game_args = GAME_ARGS
    if args.bots_cfg:
        game_args += f" +viz_bots_path {args.bots_cfg}"
    game.add_game_args(game_args)
    game.set_mode(vzd.Mode.PLAYER)
    game.set_seed(args.seed)
    game.init()
    return game


def add_bots(game, n):
    game.send_game_command("removebots")
    for _ in range(n):
        game.send_game_command("addbot")


def game_arguments(p):
    """The game flags make_game reads (shared with sb3_train.py)."""
    p.add_argument("--wad", required=True)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--height", type=int, default=144)
    p.add_argument("--map", default="MAP01")
    p.add_argument("--bots-cfg")
    p.add_argument("--bots", type=int, default=8)
    p.add_argument("--timeout", type=int, default=5250)
    return p


def main():
    p = game_arguments(argparse.ArgumentParser(description=__doc__))
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = random.Random(args.seed)
    game = make_game(args)
    add_bots(game, args.bots)
    episodes = 1
    done = 0
    start = None
    while done < args.steps + args.warmup:
        if done == args.warmup:
            start = time.perf_counter()
        if game.is_episode_finished():
            game.new_episode()
            add_bots(game, args.bots)
            episodes += 1
        if game.is_player_dead():
            game.respawn_player()
        state = game.get_state()
        if state is not None:
            _ = state.screen_buffer, state.labels_buffer, state.labels, state.game_variables
        game.make_action(ACTIONS[rng.randrange(18)], 4)
        done += 1
    seconds = time.perf_counter() - start
    game.close()
    print(json.dumps({"steps": args.steps, "seconds": seconds,
                      "steps_per_second": args.steps / seconds, "episodes": episodes}))


if __name__ == "__main__":
    main()
