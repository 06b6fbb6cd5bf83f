"""Every relative link and every repository path the README and docs name exists, so that a
reader who follows one is never sent nowhere (links to anchors are checked for the file)."""
import glob
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TOP = ("src/", "docs/", "config/", "bench/", "scripts/", "tests/", "examples/",
       "requirements/", ".ci/")
# Placeholders a text uses for a user's own names, not paths of this repository.
PLACEHOLDER = re.compile(r"[<>*{}]|NAME|RUN_DIR|\.\.\.")
PAGES = ["README.md", *sorted(os.path.relpath(p, ROOT) for p in
                               glob.glob(os.path.join(ROOT, "docs", "**", "*.md"),
                                         recursive=True))]


def missing_in(text: str, folder: str) -> list[str]:
    """The relative links and repository paths in a page's text that do not exist."""
    missing = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        if not os.path.exists(os.path.normpath(os.path.join(folder, target.split("#")[0]))):
            missing.append(f"link {target}")
    for token in re.findall(r"`([^`\s]+)`", text):
        path = token.rstrip(".,:;)").split("::")[0]
        if path.startswith(TOP) and not PLACEHOLDER.search(path):
            if not os.path.exists(os.path.join(ROOT, path.split(":")[0])):
                missing.append(f"path {path}")
    return missing


@pytest.mark.parametrize("page", PAGES)
def test_every_link_and_path_a_page_names_exists(page):
    text = open(os.path.join(ROOT, page)).read()
    missing = missing_in(text, os.path.dirname(os.path.join(ROOT, page)))
    assert not missing, f"{page} names what does not exist: {missing}"


def test_the_check_finds_missing_links_and_paths_and_passes_placeholders():
    text = ("See [the deploy page](docs/deploy.md#the-file), [gone](docs/gone.md), "
            "[a site](https://example.org), `src/cdp_core/cdp_core/export.py`, "
            "`config/examples/nothing.yaml`, `RUN_DIR/checkpoints/best.pt`, "
            "`tests/unit/test_docs.py::test_x`.")
    assert missing_in(text, ROOT) == ["link docs/gone.md", "path config/examples/nothing.yaml"]
