"""The README's Python quickstart runs verbatim, so it cannot rot."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def _quickstart() -> str:
    text = README.read_text()
    section = text.split("## Quickstart", 1)[1]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert blocks, "the Quickstart section has no python block"
    return blocks[0]


def test_quickstart_runs(capsys) -> None:
    namespace: dict = {}
    exec(compile(_quickstart(), "README.md:quickstart", "exec"), namespace)
    controller = namespace["controller"]
    assert controller.n_builds == 1
    assert np.all(np.isfinite(namespace["x"]))
    printed = capsys.readouterr().out.split()
    assert printed[0] in ("plan", "shifted", "backup")


def test_readme_commands_match_ci() -> None:
    """The test command in the README is the one .ci/run executes."""
    text = README.read_text()
    command = re.search(r"&& (python -m pytest[^`\n]*)", text).group(1).strip()
    ci = (README.parent / ".ci" / "run").read_text()
    assert command in ci
    assert "pip install torch==2.13.0" in text and "torch==2.13.0" in ci


def _section_block(title: str) -> str:
    # up to the next heading (## or deeper: a subsection is a section of its own; a
    # comment in a code block has one #)
    section = README.read_text().split(f"## {title}\n", 1)[1]
    section = re.split(r"\n#{2,6} ", section, maxsplit=1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)
    assert len(blocks) == 1, f"the {title} section must hold one python block"
    return blocks[0]


def test_bring_your_own_system_runs(capsys) -> None:
    namespace: dict = {}
    exec(compile(_section_block("Bring your own system"), "README.md:own-system", "exec"),
         namespace)
    plant, backup = namespace["plant"], namespace["backup"]
    certificate, record = namespace["certificate"], namespace["record"]
    assert certificate.level > 0 and record.n_violations == 0
    printed = capsys.readouterr().out
    assert "certified level" in printed and "0 violations" in printed
    # The stated constant holds on the certified set: the true closed loop's Jacobian in
    # the cost-to-go norm, on a grid of it (finite differences of the true step).
    P = backup.cost_to_go
    root = np.linalg.cholesky(P).T
    states = certificate.ellipsoid.sample_interior(400, np.random.default_rng(0))
    eps, worst = 1e-6, 0.0
    for x in states:
        J = np.column_stack([(plant.step(x + eps * e, backup(x + eps * e))
                              - plant.step(x - eps * e, backup(x - eps * e))) / (2 * eps)
                             for e in np.eye(2)])
        worst = max(worst, float(np.linalg.norm(root @ J @ np.linalg.inv(root), 2)))
    assert worst <= 1.1, worst
    # And the true plant, as an oracle, never leaves what was certified.
    import safempc as sm
    report = sm.verify_safe_set(plant, backup, certificate.polytope(), n_samples=300,
                                rng=np.random.default_rng(1))
    assert report.passed, report


def test_the_four_state_block_runs_and_plans(capsys) -> None:
    """The cart-pole block of "All of it on a 4-state system": its loop keeps the
    constraints, plans in the share it prints (the README quotes it), builds its NLP once
    and applies the designed gains."""
    namespace: dict = {}
    exec(compile(_section_block("All of it on a 4-state system"), "README.md:four-state",
                 "exec"), namespace)
    record, controller = namespace["record"], namespace["controller"]
    share = float(np.mean(record.sources == "plan"))
    assert record.n_violations == 0 and share > 0 and controller.n_builds == 1
    np.testing.assert_array_equal(controller.gains, namespace["design"].gains)
    printed = capsys.readouterr().out
    assert printed.strip() == f"0 violations; {share} planned"
    # The README's figure, within 3 of the 30 steps: solver paths may differ in the last
    # digits between machines, which can flip a step or two, not the story.
    quoted = re.search(r"It prints `0 violations; ([.0-9]+) planned`: a new plan in (\d+) "
                       r"of the 30 steps", " ".join(README.read_text().split()))
    assert quoted and int(quoted.group(2)) == round(30 * float(quoted.group(1)))
    assert abs(float(quoted.group(1)) - share) <= 0.1


def test_gain_design_block_runs_after_the_quickstart(capsys) -> None:
    """The "Gains that shrink the tube" block, on the quickstart's controller."""
    namespace: dict = {}
    exec(compile(_quickstart(), "README.md:quickstart", "exec"), namespace)
    exec(compile(_section_block("Gains that shrink the tube"), "README.md:gains", "exec"),
         namespace)
    design, controller = namespace["design"], namespace["controller"]
    assert design.usage <= design.initial_usage
    np.testing.assert_array_equal(controller.gains, design.gains)
    assert controller.n_builds == 1


def test_safety_filter_example_runs(capsys) -> None:
    """The filter around a random agent: no violation in 100 noisy steps, one NLP build,
    every transition learned (25 initial points, capacity 60)."""
    namespace: dict = {}
    exec(compile(_section_block("A safety filter for any agent"), "README.md:filter",
                 "exec"), namespace)
    controller = namespace["controller"]
    assert namespace["violations"] == 0
    assert controller.n_builds == 1
    assert controller.model.Z_.shape[0] == 60
    printed = capsys.readouterr().out.split()
    assert printed[0] == "0" and printed[1] == "violations;"
    assert printed[2] in ("passed", "projected", "previous", "backup")


def test_terminal_invariance_block_runs_after_the_quickstart(capsys) -> None:
    """The "Plans that can be continued" block: a controller with the rows, built once,
    that plans from the origin."""
    namespace: dict = {}
    exec(compile(_quickstart(), "README.md:quickstart", "exec"), namespace)
    exec(compile(_section_block("Plans that can be continued"), "README.md:invariance",
                 "exec"), namespace)
    controller = namespace["controller"]
    assert controller.config.terminal_invariance.steps == 20
    assert controller.problem.rows["terminal_invariance"].size == 20 * \
        controller.config.safe_set.n_rows
    controller.step(np.zeros(2))
    assert controller.info.source.value == "plan"


def test_the_noise_bound_block_runs_and_its_comment_holds(capsys) -> None:
    """The block in "What the guarantee rests on": the config carries the bound's box, and
    the radii its comment quotes are the printed ones."""
    namespace: dict = {}
    exec(compile(_section_block("What the guarantee rests on"), "README.md:noise", "exec"),
         namespace)
    bound, config = namespace["bound"], namespace["config"]
    np.testing.assert_array_equal(config.noise_box, bound.box)
    assert config.noise_shape is None and config.tube == "zonotope"
    box_radius, radius = (float(v) for v in capsys.readouterr().out.split())
    assert (round(box_radius, 2), round(radius, 2)) == (4.05, 4.29)
    assert "# 4.05 sigma per coordinate; the ellipsoid's 4.29" in README.read_text()


def test_the_readme_figures_exist_and_every_kept_figure_is_shown() -> None:
    """Every image the README links is a file of the repository, and every figure kept in
    ``experiments/figures/`` is shown by the README (none left behind by a rename) and
    listed in ``experiments/README.md``, which says what command draws it."""
    root = README.parent
    linked = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", README.read_text())
    assert linked and all((root / path).is_file() for path in linked), linked
    kept = {f"experiments/figures/{p.name}" for p in (root / "experiments" / "figures").iterdir()}
    assert kept == {path for path in linked if path.startswith("experiments/figures/")}
    listing = (root / "experiments" / "README.md").read_text()
    assert all(f"`{Path(path).name}`" in listing for path in kept), kept


def _listed(items: list[str]) -> str:
    """"a", "a and b", "a, b and c"."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _table_after(text: str, heading: str) -> list[list[str]]:
    """The cells of the body rows of the first markdown table after ``heading``."""
    lines = text[text.index(heading):].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_the_readme_in_figures_repeats_its_sections() -> None:
    """The README's "In figures" section states what the sections below it state (and
    ``tests/experiments/test_registry.py`` checks those against the kept runs): the full
    cart-pole grid's failures, the H = 0 run's plan shares, the first tube's rows that
    never planned, the tube sizes, the pendulum's plans, the backend table's range of
    median times and the coverage of the full grid's premise bullet."""
    text = README.read_text()
    start = text.index("## In figures")
    end = text.index("\n## ", start + 3)
    brief = " ".join(text[start:end].split())
    rest = " ".join((text[:start] + text[end:]).split())
    grid = _table_after(text, "#### The tube that fits")
    safempc = [row for row in grid if row[0].startswith("SafeMPC")]
    assert len(safempc) == 20 and all(row[1] == "0" for row in safempc)
    assert f"failed in none of its {48 * len(safempc)} episodes" in brief
    cautious = [(re.search(r"horizon (\d+)", row[0]).group(1), row[1]) for row in grid
                if row[0].startswith("cautious")]
    assert cautious
    assert (f"failed in {_listed([n for _, n in cautious])} of its 48 with horizons "
            f"{_listed([h for h, _ in cautious])}") in brief
    shares = re.search(r"a new plan in ([\d, and]+) % of all steps for T = 1\.\.5", rest)
    assert f"With H = 0 a new verified plan in {shares.group(1)} % of the steps" in brief
    first = _table_after(text, "#### The old tube")
    assert all(row[4].startswith("0 / ") for row in first
               if re.match(r"SafeMPC T = [345],", row[0]))
    assert any(not row[4].startswith("0 / ") for row in first
               if row[0].startswith("SafeMPC T = 2,"))
    assert "never planned beyond T = 2 there" in brief
    sizes = {row[0]: row[1].split()[0] for row in _table_after(text, "**Tube sizes per T.**")}
    assert (f"a largest half-width of {sizes['3']} and {sizes['5']} (medians over the six "
            "seeds' first-episode GPs)") in brief
    old = re.search(r"reached a largest semi-axis of [\d.]+, [\d.]+, ([\d.]+), [\d,]+ and "
                    r"([\d.e]+) for seed 0", rest)
    assert f"largest semi-axis reached {old.group(1)} and {old.group(2)}" in brief
    assert "Every step found a verified plan and no constraint was violated" in rest
    assert "in static exploration every one of the 25,000 restarts found a plan" in rest
    assert "every one of the 25,000 restarts of static exploration found a verified plan" \
        in brief
    backends = _table_after(text, "How fast each backend is")
    ipopt = [float(row[1].split()[0]) for row in backends]
    rti = [float(row[3].split()[0]) for row in backends]
    assert (f"{min(ipopt)}-{max(ipopt)} ms with Ipopt and {min(rti)}-{max(rti)} ms with the "
            "real-time iteration") in brief
    assert backends[0][0].startswith("pendulum") and "25 GP points" in backends[0][0]
    assert backends[-1][0].startswith("cart-pole") and "150 GP points" in backends[-1][0]
    premise = re.search(r"The premise\.\*\* Over the transitions the SafeMPC rows visited, the "
                        r"beta sigma intervals held in ([\d.]+)-100 % of the steps", rest)
    assert (f"beta sigma intervals held in {premise.group(1)}-100 % of the visited steps per "
            "output") in brief
