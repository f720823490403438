"""The README's interface tables are the ones the code renders (topics, services, parameters)."""

from pathlib import Path

from amb_bringup.interface import BEGIN, END, render

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_interface_block_is_current():
    text = README.read_text()
    block = text[text.index(BEGIN):text.index(END) + len(END)]
    assert block == render(), ("README interface tables are stale: run "
                               "python -m amb_bringup.interface --update README.md")


def test_the_readme_cnc_example_is_the_tested_file_and_imports_nothing_of_the_project():
    import ast
    text = README.read_text()
    block = text.split("Its core:\n\n```python\n", 1)[1].split("```", 1)[0]
    example = (README.parent / "examples" / "minimal_cnc.py").read_text()
    assert block.strip() in example  # the README shows the file the e2e test runs
    imported = set()
    for node in ast.walk(ast.parse(example)):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module.split(".")[0])
    assert imported <= {"time", "rclpy", "std_msgs", "std_srvs"}, imported
