"""How much one scenario file may make the reader build: :class:`ReadLimits`.

A ScenarioNet file comes from outside, so the reader bounds what it builds from it. The pickle budgets scale
with the file's size on disk (an honest file builds about as much as it holds); the scenario caps are
absolute (featurising costs grow with the square of the agent count). A file over a limit is refused with a
:class:`pcm_lite.data.canonical.ScenarioFormatError` naming it, and counted where a dataset is built.

**Plausible values.** A finite but absurd number (a position of 1e30 m, a speed of 1e30 m/s) passes every
NaN check and surfaces much later as a "non-finite loss". So the reader also bounds what a track may hold at
its *valid* steps (garbage at invalid steps is masked everywhere and left alone): a position within
``max_position_offset`` (100 km) of the scene's reference (the median of the tracks' first valid positions;
real scenes span a few km, the real data seen so far stays within 2 km of it), that reference within
``max_coordinate`` (10^8 m, beyond any map projection's coordinates) of the origin, a speed (the norm of the
recorded velocity) up to ``max_speed`` (100 m/s = 360 km/h, above any road vehicle; real Waymo tracks reach
67 m/s), and a length and width in (0, ``max_size``] (30 m: a long articulated truck is under 26 m; real
tracks range 0.3-13 m). A track outside them makes its file a counted skip (``implausible_value``); a map
feature with a point farther than ``max_position_offset`` from the reference is dropped and counted. Heights
are not read (no feature uses them), so they are not checked.

**Bounded output.** The memory a file makes the dataset build is its samples (58 KB each at the lite sizes,
425 KB at the paper's) times their number, which neither the pickle budgets nor the caps above bound: 30
tracks sharing one state dict of 25,000 steps fit in 833 KB (the pickle memo stores the dict once, the ~30 MB
it unfolds to stay under ``min_bytes``, and 30 agents and 25,000 steps are each within ``max_agents`` and
``max_steps``, which bound one factor each), yet at a window every 10 steps they are 74,760 samples (8.5 GB
measured). So a file may give at most ``max_samples_per_file`` samples, counted from the chosen (track,
window) pairs before any sample is built; more makes it a counted skip (``too_many_samples``). The most any
real file gives here is 173 at the default options and 8,522 with every track of a 20 s Waymo scene at every
step (``--targets all --stride 1``, the most the options can ask); the cap, 20,000, leaves 2.3x over that (and
115x at the defaults) and holds a file's samples to 1.2 GB at the lite sizes. There is no cap per run: a real
dataset in memory may rightly be large (nuScenes at the paper's sizes: 14 GB), and one too large for memory is
preprocessed and streamed. Every id or name copied into each sample's meta (the scenario id, the track ids,
the dataset and city names) holds at most ``max_string_chars`` characters (1,024; the real ones hold up to 32,
a nuScenes token, and a nuScenes prediction window's id about 76), else the file is a counted skip
(``too_long_string``).

``ReadLimits()`` is generous for every real database seen so far (Waymo scenes hold up to a few hundred
agents and under 2,000 map features, real files build under 10x their size); pass your own to
:class:`pcm_lite.data.dataset.ScenarioDataset` (``limits=``) or to the readers of
:mod:`pcm_lite.data.scenarionet` to tighten or widen them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class ReadLimits:
    """Budgets of the pickle reader (relative to the file size) and caps on one scenario's contents.

    The unfolded size counts every reference to a shared object again (a list referenced a million times
    through the pickle memo counts a million times), which is what code that walks or converts the result
    (``np.asarray``, ``repr``, ``json``) would pay.
    """

    max_file_bytes: int = 1 << 30  #: larger files are refused before they are read
    elements_per_byte: float = 4.0  #: unfolded objects built per byte of the file ...
    min_elements: int = 1 << 20  #: ... but always at least this many
    bytes_per_byte: float = 32.0  #: estimated bytes of memory built per byte of the file ...
    min_bytes: int = 64 << 20  #: ... but always at least this many
    max_depth: int = 64  #: containers nested deeper are refused (real files nest 7 deep)
    max_agents: int = 2000  #: tracks per scenario; more is refused and counted (``too_many_agents``)
    max_map_features: int = 20000  #: map features per scenario (``too_many_map_features``)
    max_steps: int = 100_000  #: scenario length T in steps (10,000 s at 10 Hz)
    #: metres a valid track position (or a map point) may lie from the scene's reference
    max_position_offset: float = 1e5
    max_coordinate: float = 1e8  #: metres the scene's reference may lie from the origin
    max_speed: float = 100.0  #: m/s, the norm of a track's recorded velocity at a valid step
    max_size: float = 30.0  #: metres; a track's length and width at a valid step lie in (0, max_size]
    #: samples one file may give ((track, window) pairs chosen as targets); more: ``too_many_samples``
    max_samples_per_file: int = 20_000
    #: characters of an id or name that every sample's meta copies (scenario id, track ids, dataset, city)
    max_string_chars: int = 1024

    def elements_for(self, file_bytes: int) -> int:
        """The unfolded element budget of a file of ``file_bytes`` bytes."""
        return max(self.min_elements, int(self.elements_per_byte * file_bytes))

    def bytes_for(self, file_bytes: int) -> int:
        """The memory budget (estimated bytes) of a file of ``file_bytes`` bytes."""
        return max(self.min_bytes, int(self.bytes_per_byte * file_bytes))

    def to_dict(self) -> dict:
        """The fields as a plain dict (part of the dataset cache's identity)."""
        return asdict(self)


#: The limits used when none are given.
DEFAULT_LIMITS = ReadLimits()
