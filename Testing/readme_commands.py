"""Print the README's N-th set-up command (1: install and run the demo, 2: install and run the tests).

The commands are the lines of README.md's first fenced code block; .ci/run runs the second.
"""

import sys
from pathlib import Path


def readme_commands(readme: Path = Path(__file__).resolve().parents[1] / "README.md") -> list[str]:
    block = readme.read_text().split("```")[1]
    return [line.strip() for line in block.splitlines()[1:] if line.strip()]


if __name__ == "__main__":
    print(readme_commands()[int(sys.argv[1]) - 1])
