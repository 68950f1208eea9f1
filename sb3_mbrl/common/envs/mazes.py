"""
Grid mazes from Sutton & Barto, "Reinforcement Learning: An Introduction" (2nd ed., 2018), chapter 8.

- :class:`DynaMaze`: Example 8.1 (Figure 8.2), a fixed 6x9 maze.
- :class:`BlockingMaze`: Example 8.2 (Figure 8.4), the short path is blocked after ``change_step`` env steps.
- :class:`ShortcutMaze`: Example 8.3 (Figure 8.5), a shorter path opens after ``change_step`` env steps.

Observations are the cell index ``row * n_cols + col`` (``Discrete(n_rows * n_cols)``, wall cells included but
unreachable), actions are ``Discrete(4)``: 0 up, 1 down, 2 right, 3 left (the book's order). A move into a wall or
off the grid leaves the agent in place. The reward is 1 on reaching the goal, which ends the episode, 0 otherwise.
There is no time limit, as in the book; pass ``max_episode_steps`` to ``gymnasium.make`` (e.g. for evaluation
episodes of a greedy policy that could walk into a wall forever).

For the changing mazes the step counter runs across episodes (``reset()`` does not clear it): the book changes
the maze after a number of *total* time steps. ``total_steps`` exposes the counter.
"""

from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Row, column moves for the actions up, down, right, left
_MOVES = ((-1, 0), (1, 0), (0, 1), (0, -1))
_ACTION_NAMES = ("up", "down", "right", "left")


def _parse_layout(layout: tuple[str, ...]) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """
    Parse a layout of strings ('#' wall, 'S' start, 'G' goal, '.' free).

    :param layout: One string per row
    :return: Boolean wall array, start and goal positions
    """
    n_cols = len(layout[0])
    assert all(len(row) == n_cols for row in layout), "All rows of a maze layout must have the same length"
    walls = np.array([[char == "#" for char in row] for row in layout], dtype=bool)
    start = goal = None
    for row_idx, row in enumerate(layout):
        for col_idx, char in enumerate(row):
            if char == "S":
                start = (row_idx, col_idx)
            elif char == "G":
                goal = (row_idx, col_idx)
    assert start is not None and goal is not None, "A maze layout needs one 'S' and one 'G'"
    return walls, start, goal


class GridMaze(gym.Env):
    """
    Deterministic grid maze whose walls may change once, after ``change_step`` total env steps.

    :param layout: Rows of the maze: '#' wall, 'S' start, 'G' goal, '.' free
    :param changed_layout: Rows of the maze after the change (same size, start and goal), or None for a fixed maze
    :param change_step: Number of total env steps (counted across episodes) after which ``changed_layout``
        replaces ``layout``; ignored when ``changed_layout`` is None
    :param render_mode: None, "ansi" (``render()`` returns the maze as a string), "human" (prints it) or
        "rgb_array" (an image, 16 pixels per cell; SB3 asks for it when it makes an env from its id)
    """

    metadata: dict[str, Any] = {"render_modes": ["ansi", "human", "rgb_array"], "render_fps": 4}

    def __init__(
        self,
        layout: tuple[str, ...] = (),
        changed_layout: tuple[str, ...] | None = None,
        change_step: int | None = None,
        render_mode: str | None = None,
    ):
        if len(layout) == 0:
            raise ValueError("GridMaze needs a layout: use DynaMaze, BlockingMaze, ShortcutMaze or pass rows of text")
        self._walls, self.start, self.goal = _parse_layout(layout)
        self._changed_walls = None
        if changed_layout is not None:
            changed_walls, changed_start, changed_goal = _parse_layout(changed_layout)
            if changed_walls.shape != self._walls.shape or (changed_start, changed_goal) != (self.start, self.goal):
                raise ValueError("The changed layout must keep the size, the start and the goal of the maze")
            if change_step is None or change_step < 0:
                raise ValueError(f"A changing maze needs change_step >= 0, got {change_step}")
            self._changed_walls = changed_walls
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.change_step = change_step
        self.render_mode = render_mode
        self.n_rows, self.n_cols = self._walls.shape
        self.observation_space: spaces.Discrete = spaces.Discrete(self.n_rows * self.n_cols)
        self.action_space: spaces.Discrete = spaces.Discrete(len(_MOVES))
        self.total_steps = 0
        self._position = self.start

    @property
    def walls(self) -> np.ndarray:
        """Boolean array of the walls currently in place."""
        if self._changed_walls is not None and self.total_steps >= cast(int, self.change_step):
            return self._changed_walls
        return self._walls

    @property
    def changed(self) -> bool:
        """Whether the maze has switched to its changed layout."""
        return self._changed_walls is not None and self.total_steps >= cast(int, self.change_step)

    def to_state(self, position: tuple[int, int]) -> int:
        """Cell index of a (row, col) position."""
        return position[0] * self.n_cols + position[1]

    def to_position(self, state: int) -> tuple[int, int]:
        """(row, col) position of a cell index."""
        return divmod(int(state), self.n_cols)

    def next_position(self, position: tuple[int, int], action: int) -> tuple[int, int]:
        """
        Deterministic transition of the current maze (walls as they are now).

        :param position: (row, col) before the move
        :param action: 0 up, 1 down, 2 right, 3 left
        :return: (row, col) after the move
        """
        d_row, d_col = _MOVES[int(action)]
        row, col = position[0] + d_row, position[1] + d_col
        if 0 <= row < self.n_rows and 0 <= col < self.n_cols and not self.walls[row, col]:
            return row, col
        return position

    def shortest_path_length(self) -> int:
        """Number of steps of the shortest path from start to goal in the current maze (breadth-first search)."""
        distances = {self.start: 0}
        frontier = [self.start]
        while frontier:
            next_frontier = []
            for position in frontier:
                if position == self.goal:
                    return distances[position]
                for action in range(len(_MOVES)):
                    neighbour = self.next_position(position, action)
                    if neighbour not in distances:
                        distances[neighbour] = distances[position] + 1
                        next_frontier.append(neighbour)
            frontier = next_frontier
        raise RuntimeError("The goal cannot be reached from the start")

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        # total_steps is deliberately kept: the maze changes after a number of steps across episodes
        self._position = self.start
        if self.render_mode == "human":
            self.render()
        return self.to_state(self._position), {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"Invalid action {action!r}, expected an integer in [0, {self.action_space.n})")
        self._position = self.next_position(self._position, int(action))
        # The step counts towards the change once it is taken: the move of step change_step + 1 is the first
        # one in the changed maze
        self.total_steps += 1
        terminated = self._position == self.goal
        reward = 1.0 if terminated else 0.0
        if self.render_mode == "human":
            self.render()
        return self.to_state(self._position), reward, terminated, False, {}

    def _cell_chars(self) -> list[list[str]]:
        walls = self.walls
        chars = [["#" if wall else "." for wall in row] for row in walls]
        chars[self.start[0]][self.start[1]] = "S"
        chars[self.goal[0]][self.goal[1]] = "G"
        chars[self._position[0]][self._position[1]] = "A"
        return chars

    def render(self) -> str | np.ndarray | None:
        chars = self._cell_chars()
        if self.render_mode == "rgb_array":
            colours = {".": (255, 255, 255), "#": (64, 64, 64), "S": (160, 200, 255), "G": (120, 220, 120), "A": (230, 60, 60)}
            cells = np.array([[colours[char] for char in row] for row in chars], dtype=np.uint8)
            return np.repeat(np.repeat(cells, 16, axis=0), 16, axis=1)
        text = "\n".join("".join(row) for row in chars) + "\n"
        if self.render_mode == "human":
            print(text)
            return None
        return text


# Example 8.1, Figure 8.2: start (2, 0), goal (0, 8), shortest path 14 steps
DYNA_MAZE = (
    ".......#G",
    "..#....#.",
    "S.#....#.",
    "..#......",
    ".....#...",
    ".........",
)

# Examples 8.2 and 8.3 (Figures 8.4 and 8.5): start (5, 3), goal (0, 8), a barrier in row 3
_BARRIER_OPEN_RIGHT = (
    "........G",
    ".........",
    ".........",
    "########.",
    ".........",
    "...S.....",
)
_BARRIER_OPEN_LEFT = (
    "........G",
    ".........",
    ".........",
    ".########",
    ".........",
    "...S.....",
)
_BARRIER_OPEN_BOTH = (
    "........G",
    ".........",
    ".........",
    ".#######.",
    ".........",
    "...S.....",
)


class DynaMaze(GridMaze):
    """
    Dyna Maze of Sutton & Barto (2018), Example 8.1: 6x9 grid, start (2, 0), goal (0, 8), shortest path 14 steps.

    :param render_mode: None, "ansi", "human" or "rgb_array"
    """

    def __init__(self, render_mode: str | None = None):
        super().__init__(DYNA_MAZE, render_mode=render_mode)


class BlockingMaze(GridMaze):
    """
    Blocking Maze of Sutton & Barto (2018), Example 8.2: the path right of the barrier (10 steps) is blocked after
    ``change_step`` total env steps and a longer path left of it (16 steps) opens.

    :param change_step: Number of total env steps (across episodes) before the barrier moves (1000 in the book)
    :param render_mode: None, "ansi", "human" or "rgb_array"
    """

    def __init__(self, change_step: int = 1000, render_mode: str | None = None):
        super().__init__(_BARRIER_OPEN_RIGHT, _BARRIER_OPEN_LEFT, change_step=change_step, render_mode=render_mode)


class ShortcutMaze(GridMaze):
    """
    Shortcut Maze of Sutton & Barto (2018), Example 8.3: the path left of the barrier (16 steps) stays open and
    a shorter one right of it (10 steps) opens after ``change_step`` total env steps.

    :param change_step: Number of total env steps (across episodes) before the shortcut opens (3000 in the book)
    :param render_mode: None, "ansi", "human" or "rgb_array"
    """

    def __init__(self, change_step: int = 3000, render_mode: str | None = None):
        super().__init__(_BARRIER_OPEN_LEFT, _BARRIER_OPEN_BOTH, change_step=change_step, render_mode=render_mode)


MAZE_IDS = {
    "sb3_mbrl/DynaMaze-v0": "sb3_mbrl.common.envs.mazes:DynaMaze",
    "sb3_mbrl/BlockingMaze-v0": "sb3_mbrl.common.envs.mazes:BlockingMaze",
    "sb3_mbrl/ShortcutMaze-v0": "sb3_mbrl.common.envs.mazes:ShortcutMaze",
}


def register_mazes() -> None:
    """Register the mazes with Gymnasium (no time limit, as in the book); calling it again is harmless."""
    for env_id, entry_point in MAZE_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)
