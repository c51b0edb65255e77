"""Synthetic world presets: city styles and data-set sizes (see ``docs/synthetic.md``)."""

from __future__ import annotations

from dataclasses import dataclass, field

SYNTH_VERSION = "1"  # bump when the generator's output changes for the same preset and seed


@dataclass(frozen=True)
class CityStyle:
    """Look and layout of one synthetic city (colours RGB in [0, 1], sizes in metres)."""

    name: str
    lat: float  # anchor latitude of the tile lattice (a real-looking place)
    lon: float
    block_m: tuple[float, float]  # block side range
    road_m: tuple[float, float]  # road width range (sidewalks excluded)
    sidewalk_m: float
    lot_m: tuple[float, float]  # lot frontage range
    height_m: tuple[float, float]  # building height range
    p_building: float  # share of lots with a building (rest: park or bare lot)
    p_park: float  # share of the remaining lots that are parks (others: bare "other" ground)
    street_tree_every_m: float  # 0: no street trees
    p_repeat: float  # share of buildings drawn from the city's small catalogue (look-alikes)
    facades: tuple[tuple[float, float, float], ...]
    roofs: tuple[tuple[float, float, float], ...]
    road_rgb: tuple[float, float, float] = (0.28, 0.28, 0.30)
    sidewalk_rgb: tuple[float, float, float] = (0.62, 0.60, 0.57)
    grass_rgb: tuple[float, float, float] = (0.36, 0.52, 0.24)
    tree_rgb: tuple[float, float, float] = (0.18, 0.36, 0.16)
    bare_rgb: tuple[float, float, float] = (0.55, 0.46, 0.34)
    sky_rgb: tuple[float, float, float] = (0.55, 0.72, 0.92)
    sun_az_deg: float = 150.0  # compass azimuth of the sun
    sun_elev_deg: float = 50.0
    sat_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # colour cast of the satellite sensor


STYLES: dict[str, CityStyle] = {
    s.name: s
    for s in (
        CityStyle(  # dense and tall, grey-brown (NewYork-like)
            "SynthA",
            40.7350,
            -73.9900,
            (45, 70),
            (10, 14),
            3.0,
            (10, 18),
            (14, 40),
            0.9,
            0.5,
            12.0,
            0.45,
            facades=((0.55, 0.40, 0.32), (0.62, 0.60, 0.56), (0.45, 0.45, 0.48), (0.70, 0.62, 0.50)),
            roofs=((0.35, 0.35, 0.36), (0.50, 0.48, 0.45), (0.28, 0.30, 0.33)),
            sun_az_deg=140.0,
            sun_elev_deg=55.0,
            sat_tint=(0.95, 0.98, 1.05),
        ),
        CityStyle(  # leafy, medium height (Seattle-like)
            "SynthB",
            47.6150,
            -122.3300,
            (50, 80),
            (9, 12),
            2.5,
            (12, 22),
            (6, 20),
            0.7,
            0.8,
            9.0,
            0.5,
            facades=((0.78, 0.76, 0.70), (0.50, 0.56, 0.60), (0.66, 0.50, 0.40)),
            roofs=((0.42, 0.30, 0.25), (0.30, 0.32, 0.30), (0.55, 0.55, 0.55)),
            grass_rgb=(0.30, 0.50, 0.25),
            tree_rgb=(0.15, 0.32, 0.15),
            sky_rgb=(0.66, 0.72, 0.80),
            sun_az_deg=200.0,
            sun_elev_deg=40.0,
            sat_tint=(1.0, 1.02, 0.98),
        ),
        CityStyle(  # low, pastel (SanFrancisco-like)
            "SynthC",
            37.7800,
            -122.4150,
            (40, 60),
            (10, 13),
            2.5,
            (7, 12),
            (5, 14),
            0.85,
            0.6,
            15.0,
            0.6,
            facades=((0.90, 0.82, 0.66), (0.70, 0.82, 0.85), (0.92, 0.72, 0.70), (0.85, 0.85, 0.80)),
            roofs=((0.62, 0.40, 0.30), (0.70, 0.70, 0.68), (0.45, 0.42, 0.40)),
            road_rgb=(0.33, 0.32, 0.32),
            sidewalk_rgb=(0.72, 0.70, 0.66),
            grass_rgb=(0.50, 0.56, 0.30),
            sun_az_deg=170.0,
            sun_elev_deg=62.0,
            sat_tint=(1.05, 1.0, 0.95),
        ),
        CityStyle(  # wide streets, tall, dark glass (Chicago-like)
            "SynthD",
            41.8800,
            -87.6300,
            (55, 85),
            (14, 18),
            3.5,
            (14, 26),
            (18, 48),
            0.85,
            0.4,
            14.0,
            0.4,
            facades=((0.30, 0.36, 0.42), (0.52, 0.50, 0.46), (0.24, 0.26, 0.30), (0.65, 0.55, 0.45)),
            roofs=((0.40, 0.40, 0.40), (0.25, 0.25, 0.27), (0.52, 0.50, 0.48)),
            road_rgb=(0.24, 0.24, 0.25),
            sky_rgb=(0.50, 0.66, 0.88),
            sun_az_deg=120.0,
            sun_elev_deg=45.0,
            sat_tint=(0.97, 0.97, 1.03),
        ),
        CityStyle(  # KITTI-like suburb, training area (Karlsruhe latitude: 0.19583 m/px at 512 px)
            "SynthK1",
            49.0150,
            8.4300,
            (50, 90),
            (7, 10),
            2.0,
            (12, 20),
            (6, 16),
            0.6,
            0.7,
            10.0,
            0.5,
            facades=((0.85, 0.83, 0.76), (0.80, 0.70, 0.55), (0.70, 0.70, 0.72)),
            roofs=((0.55, 0.25, 0.20), (0.35, 0.33, 0.33), (0.60, 0.35, 0.28)),
            sun_az_deg=160.0,
            sun_elev_deg=48.0,
        ),
        CityStyle(  # KITTI-like suburb, cross-area test drives
            "SynthK2",
            49.0150,
            8.3500,
            (40, 70),
            (8, 11),
            2.0,
            (10, 16),
            (8, 22),
            0.75,
            0.5,
            12.0,
            0.5,
            facades=((0.76, 0.78, 0.80), (0.88, 0.80, 0.62), (0.60, 0.52, 0.48)),
            roofs=((0.30, 0.30, 0.32), (0.62, 0.30, 0.22), (0.48, 0.46, 0.44)),
            sun_az_deg=190.0,
            sun_elev_deg=52.0,
            sat_tint=(1.02, 1.0, 0.96),
        ),
    )
}


@dataclass(frozen=True)
class Preset:
    """Sizes of one synthetic data set. Tiles always cover the ground of a real tile."""

    name: str
    vigor_cities: tuple[str, ...]
    lattice: tuple[int, int]  # tile centres per city (rows, cols), 320 zoom-20 px apart
    panos_per_city: int
    pano_hw: tuple[int, int]
    tile_px: int  # VIGOR tile size; mpp = mercator_mpp(lat, 20) * 640 / tile_px
    kitti_drives: tuple[int, int]  # drives in the training area, drives in the cross area
    kitti_frames: int  # frames per drive
    pinhole_hw: tuple[int, int]
    kitti_tile_px: int  # KITTI satmap size; mpp = 0.19583 * 512 / kitti_tile_px
    world_res_m: float = 0.25  # raster cell of the heightfield world
    supersample: int = 2  # ground images rendered at this factor and area-averaged
    max_range_m: float = 120.0  # rays that meet nothing within this range see sky / haze
    margin_m: float = 60.0  # world beyond the outermost tiles / drive path
    dressd_lattice: tuple[int, int] = (3, 3)  # DReSS-D layout: tile centres per city, 112 zoom-18 px apart
    dressd_panos_per_city: int = 4  # DReSS-D layout: panoramas per city (eight cities)
    notes: dict = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "tiny",
            ("SynthA", "SynthB"),
            (3, 3),
            12,
            (64, 128),
            64,
            (1, 1),
            6,
            (48, 160),
            64,
            supersample=1,
            max_range_m=90.0,
            margin_m=45.0,
        ),
        Preset(
            "demo",
            ("SynthA", "SynthB", "SynthC", "SynthD"),
            (5, 5),
            80,
            (128, 256),
            128,
            (3, 2),
            20,
            (96, 320),
            128,
            supersample=1,  # keeps generation near a minute on 2 cores
        ),
        Preset(  # the demo's cities and look-alikes, 12.5x the panoramas: train and test errors meet
            "study",
            ("SynthA", "SynthB", "SynthC", "SynthD"),
            (9, 9),
            1000,
            (128, 256),
            128,
            (6, 4),
            40,
            (96, 320),
            128,
            supersample=1,
        ),
        Preset(  # issue 22: 4x the tiles of `study` (18 x 18 per city) and 2x its panoramas, so a
            # model cannot learn the training cities' 162 tiles by heart (docs/study.md)
            "wide",
            ("SynthA", "SynthB", "SynthC", "SynthD"),
            (18, 18),
            2000,
            (128, 256),
            128,
            (6, 4),
            40,
            (96, 320),
            128,
            supersample=1,
        ),
        Preset(
            "bench",
            ("SynthA", "SynthD"),
            (2, 2),
            4,
            (1024, 2048),
            640,
            (1, 1),
            4,
            (375, 1242),
            512,
            world_res_m=0.1,
            supersample=1,
            max_range_m=150.0,
        ),
    )
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown synthetic preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
