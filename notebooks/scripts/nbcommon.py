"""Cells shared by the build scripts of notebooks 03-05 (each notebook gets its own copy of the cell text)."""

LOAD_BATCH = r'''
def load_samples(n, feature_cfg, generator):
    """Return (Batch of n samples, source): the bundled training city (or DATA_DIR), else a random batch."""
    if DATA_DIR:
        folder = Path(DATA_DIR).expanduser()
        if not folder.is_dir():
            raise FileNotFoundError(f"DATA_DIR = {DATA_DIR!r} is not a folder")
    else:
        root = paths.sample_dir()
        cities = sorted(p.name for p in root.glob("*") if (p / "train").is_dir()) if root.is_dir() else []
        if CITY and CITY not in cities:
            raise FileNotFoundError(f"CITY = {CITY!r} has no train/ folder in {root} (found: {cities})")
        folder = root / (CITY or cities[0]) / "train" if cities else None
    if folder is None:
        print(f"no bundled city in {paths.sample_dir()}: using pcm_lite.testing.random_batch instead")
        return random_batch(feature_cfg, B=n, generator=generator), "pcm_lite.testing.random_batch"
    ds = ScenarioDataset(folder, feature_cfg, verbose=False)
    print(ds.report())
    if len(ds) == 0:
        raise RuntimeError(f"{folder}: no usable sample ({ds.report()})")
    idx = torch.randperm(len(ds), generator=generator)[:n]  # a random subset, repeatable with SEED
    return collate([ds[int(i)] for i in idx]), str(folder)
'''

DATA_PARAMS = r'''
CITY: str = ""  # city under data/sample/ ("" = the first found); a random batch if none is bundled
DATA_DIR: str = ""  # or any ScenarioNet folder (overrides CITY), e.g. real data
'''


def format_code_cells(nb):
    """ruff-format every code cell except the drift-marked package cells (CI runs `ruff check .`)."""
    import subprocess
    import sys
    from pathlib import Path

    for cell in nb.cells:
        if cell.cell_type != "code" or cell.source.startswith("# pcm_lite:"):
            continue
        if "parameters" in cell.metadata.get("tags", []):  # one `NAME: type = literal  # comment` per line
            if any(len(line) > 110 for line in cell.source.splitlines()):
                raise ValueError(f"parameters line over 110 characters:\n{cell.source}")
            continue
        res = subprocess.run([sys.executable, "-m", "ruff", "format", "--line-length", "110", "--stdin-filename", "cell.py", "-"],
                             input=cell.source, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[2])
        if res.returncode != 0:
            raise RuntimeError(f"ruff format failed on a cell:\n{cell.source[:300]}\n{res.stderr}")
        cell.source = res.stdout.rstrip("\n")
    return nb
