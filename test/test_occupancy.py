"""The map loader, transforms, inflation and batched segment checks (no ROS)."""

import struct
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import DEFAULT_MAP, MAPS, REAL_MAPS
from PIL import Image

from mdp_planner.core import occupancy
from mdp_planner.core.occupancy import (RESOLUTION_RANGE, MapLimits, MapLoadError,
                                        OccupancyGrid, distance_to_true,
                                        distance_to_true_reference)

# Every map in config/maps, so that a map added there is checked without editing this file.
SHARED_MAPS = sorted(p.stem for p in MAPS.glob('*.yaml'))


def expected_trinary(yaml_path):
    """Nav2 map_server trinary semantics computed independently (Pillow reads the PGM)."""
    meta = yaml.safe_load(open(yaml_path))
    assert meta.get('mode', 'trinary') == 'trinary', f'{yaml_path}: expectation is trinary only'
    pixels = np.asarray(Image.open(yaml_path.parent / meta['image']).convert('L'), float)
    p = pixels / 255.0 if meta.get('negate', 0) else (255.0 - pixels) / 255.0
    out = np.full(pixels.shape, -1, np.int8)
    # map_server's defaults when the YAML leaves a threshold out.
    out[p > meta.get('occupied_thresh', 0.65)] = 100
    out[p < meta.get('free_thresh', 0.25)] = 0
    return np.flipud(out), meta


def test_shared_maps_are_found():
    # An empty glob would quietly skip the parametrised map checks below.
    assert set(REAL_MAPS) <= set(SHARED_MAPS), (MAPS, SHARED_MAPS)


@pytest.mark.parametrize('name', SHARED_MAPS)
def test_real_maps_match_map_server_semantics(name):
    path = MAPS / f'{name}.yaml'
    grid = OccupancyGrid.from_yaml(str(path))
    want, meta = expected_trinary(path)
    assert grid.data.shape == want.shape
    assert grid.resolution == pytest.approx(meta['resolution'])
    assert grid.origin == pytest.approx(tuple(meta['origin']))
    for value in (0, 100, -1):
        assert (grid.data == value).sum() == (want == value).sum(), value
    np.testing.assert_array_equal(grid.data, want)


def test_known_counts_and_shapes():
    warehouse = OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml'))
    assert warehouse.data.shape == (1674, 1006)
    # The shelves are unknown (grey), not occupied: a planner must not drive through them.
    assert (warehouse.data == -1).sum() > 100_000
    assert not warehouse.free_mask()[warehouse.data < 0].any()
    depot = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    assert depot.data.shape == (307, 604) and (depot.data == -1).sum() == 0


def test_embedded_default_map_is_tb3_sandbox():
    a = OccupancyGrid.from_yaml(str(DEFAULT_MAP))
    b = OccupancyGrid.from_yaml(str(MAPS / 'tb3_sandbox.yaml'))
    np.testing.assert_array_equal(a.data, b.data)
    assert a.origin == (-10.0, -10.0, 0.0)


def write_map(tmp_path, pixels, **meta):
    """Write ``pixels`` (row 0 = top) as a binary PGM plus its YAML; return the YAML path."""
    h, w = pixels.shape
    (tmp_path / 'm.pgm').write_bytes(b'P5\n%d %d\n255\n' % (w, h) + pixels.astype(np.uint8)
                                     .tobytes())
    doc = dict(image='m.pgm', resolution=0.1, origin=[1.0, 2.0, 0.0], negate=0,
               occupied_thresh=0.65, free_thresh=0.196)
    doc.update(meta)
    path = tmp_path / 'm.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


def test_modes_negate_and_ascii_pgm(tmp_path):
    pixels = np.array([[0, 100, 128, 254, 255]])
    tri = OccupancyGrid.from_yaml(str(write_map(tmp_path, pixels)))
    assert tri.data.tolist() == [[100, -1, -1, 0, 0]]
    neg = OccupancyGrid.from_yaml(str(write_map(tmp_path, pixels, negate=1)))
    assert neg.data.tolist() == [[0, -1, -1, 100, 100]]
    scale = OccupancyGrid.from_yaml(str(write_map(tmp_path, pixels, mode='scale')))
    occ = (255 - 100) / 255
    assert scale.data[0, 1] == round((occ - 0.196) / (0.65 - 0.196) * 100)
    raw = OccupancyGrid.from_yaml(str(write_map(tmp_path, np.array([[0, 50, 100, 101]]),
                                                mode='raw')))
    assert raw.data.tolist() == [[0, 50, 100, -1]]
    (tmp_path / 'a.pgm').write_text('P2\n# comment\n3 1\n255\n0 128 255\n')
    doc = yaml.safe_load((tmp_path / 'm.yaml').read_text())
    doc.update(image='a.pgm', mode='trinary', negate=0)
    (tmp_path / 'a.yaml').write_text(yaml.safe_dump(doc))
    assert OccupancyGrid.from_yaml(str(tmp_path / 'a.yaml')).data.tolist() == [[100, -1, 0]]


def test_png_and_row_order(tmp_path):
    pixels = np.full((3, 4), 255, np.uint8)
    pixels[0, 0] = 0  # top-left of the image = last row of the grid
    Image.fromarray(pixels).save(tmp_path / 'p.png')
    (tmp_path / 'p.yaml').write_text(yaml.safe_dump(dict(
        image='p.png', resolution=0.5, origin=[0, 0, 0], occupied_thresh=0.65,
        free_thresh=0.25)))
    grid = OccupancyGrid.from_yaml(str(tmp_path / 'p.yaml'))
    assert grid.data[2, 0] == 100 and (grid.data == 100).sum() == 1
    assert grid.is_free([[0.25, 1.25]]).tolist() == [False]
    assert grid.is_free([[0.25, 0.25]]).tolist() == [True]


@pytest.mark.parametrize('case, message', [
    ('missing_yaml', 'not found'),
    ('missing_image', 'image not found'),
    ('thresholds', 'free_thresh < occupied_thresh'),
    ('truncated', 'truncated'),
    ('not_image', 'not a readable image'),
    ('negative_resolution', 'resolution must be > 0'),
    ('no_image_key', 'no "image" key'),
    ('bad_mode', 'mode'),
    ('not_yaml', 'YAML'),
])
def test_bad_input_names_the_problem(tmp_path, case, message):
    path = write_map(tmp_path, np.zeros((4, 4)))
    doc = yaml.safe_load(path.read_text())
    if case == 'missing_yaml':
        path = tmp_path / 'nope.yaml'
    elif case == 'missing_image':
        doc['image'] = 'nope.pgm'
    elif case == 'thresholds':
        doc.update(occupied_thresh=0.2, free_thresh=0.6)
    elif case == 'truncated':
        (tmp_path / 'm.pgm').write_bytes(b'P5\n4 4\n255\n' + bytes(7))
    elif case == 'not_image':
        (tmp_path / 'junk.png').write_text('this is not an image')
        doc['image'] = 'junk.png'
    elif case == 'negative_resolution':
        doc['resolution'] = -0.05
    elif case == 'no_image_key':
        del doc['image']
    elif case == 'bad_mode':
        doc['mode'] = 'fancy'
    elif case == 'not_yaml':
        path.write_text('image: [unclosed\n')
    if case not in ('missing_yaml', 'not_yaml'):
        path.write_text(yaml.safe_dump(doc))
    with pytest.raises(MapLoadError, match=message):
        OccupancyGrid.from_yaml(str(path))


def test_transforms_round_trip_with_yaw():
    grid = OccupancyGrid(np.zeros((10, 20), np.int8), 0.1, (1.0, -2.0, 0.3))
    cells = np.array([[0, 0], [19, 9], [5, 7]])
    back = grid.world_to_cell(grid.cell_to_world(cells))
    np.testing.assert_array_equal(back, cells)
    assert grid.in_bounds(np.array([[-1, 0], [20, 0], [0, 10], [3, 3]])).tolist() == [
        False, False, False, True]
    assert grid.is_free([[np.nan, 0.0], [np.inf, 1.0]]).tolist() == [False, False]


def test_from_yaml_with_yaw_rotates_the_grid_about_its_origin(tmp_path):
    # The loader keeps a yaw != 0 (it does not reject it): cell (col, row) sits at
    # origin + R(yaw) @ ((col, row) + 0.5) * resolution in the map frame.
    pixels = np.full((4, 6), 254)
    pixels[3, 5] = 0     # image bottom row = grid row 0: cell (col 5, row 0) occupied
    pixels[0, 0] = 205   # image top row = grid row 3: cell (col 0, row 3) unknown
    yaw = np.pi / 2
    grid = OccupancyGrid.from_yaml(str(write_map(tmp_path, pixels, origin=[1.0, 2.0, yaw])))
    assert grid.origin == pytest.approx((1.0, 2.0, yaw))
    assert grid.data[0, 5] == 100 and grid.data[3, 0] == -1
    assert (grid.data == 0).sum() == 22
    # Rotated a quarter turn: +col points along +y, +row along -x.
    world = grid.cell_to_world([[5, 0], [0, 3]])
    np.testing.assert_allclose(world, [[1.0 - 0.05, 2.0 + 0.55], [1.0 - 0.35, 2.0 + 0.05]],
                               atol=1e-12)
    np.testing.assert_array_equal(grid.world_to_cell(world), [[5, 0], [0, 3]])
    assert grid.is_free(world).tolist() == [False, False]
    assert grid.is_free([[1.0 - 0.05, 2.0 + 0.05]]).tolist() == [True]   # cell (0, 0)
    # Outside the rotated footprint: the unrotated rectangle's far corner is not in the map.
    assert not grid.in_bounds(grid.world_to_cell([[1.55, 2.35]])).any()
    rng = np.random.default_rng(0)
    cells = np.stack([rng.integers(0, 6, 200), rng.integers(0, 4, 200)], axis=1)
    np.testing.assert_array_equal(grid.world_to_cell(grid.cell_to_world(cells)), cells)


def test_inflation_radius_and_unknown():
    data = np.zeros((21, 21), np.int8)
    data[10, 10] = 100
    data[0, 0] = -1
    grid = OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0))
    inflated = grid.inflate(0.2)
    # Cell centres within 0.2 m of the obstacle centre: a disk of radius 2 cells.
    rr, cc = np.mgrid[0:21, 0:21]
    disk = (rr - 10) ** 2 + (cc - 10) ** 2 <= 4
    assert ((inflated.data == 100) == (disk | ((rr + cc > 0) & (rr ** 2 + cc ** 2 <= 4)))
            ).all()
    assert inflated.data[0, 0] == -1
    allowed = grid.inflate(0.2, allow_unknown=True)
    assert ((allowed.data == 100) == disk).all()
    assert allowed.is_free(allowed.cell_to_world([[0, 0]]), allow_unknown=True)[0]
    assert not allowed.is_free(allowed.cell_to_world([[0, 0]]))[0]
    with pytest.raises(ValueError):
        grid.inflate(-1.0)


@pytest.mark.parametrize('name', SHARED_MAPS)
def test_fast_distance_transform_equals_scipys_on_every_map(name):
    blocked = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml')).blocked()
    got = distance_to_true(blocked)
    assert got.dtype == np.float64
    assert np.array_equal(got, distance_to_true_reference(blocked))


def test_fast_distance_transform_equals_scipys_on_random_masks():
    pytest.importorskip('edt')  # requirements.txt has it; a distro install may not
    rng = np.random.default_rng(3)
    for _ in range(60):
        shape = tuple(rng.integers(1, 120, size=2))
        mask = rng.random(shape) < rng.choice([0.001, 0.02, 0.3, 0.9])
        mask[tuple(rng.integers(0, s) for s in shape)] = True
        # Strided input too: the grid's masks are views at times.
        for m in (mask, mask[:, ::-1], mask.T):
            assert np.array_equal(distance_to_true(m), distance_to_true_reference(m))


def test_distance_transform_without_edt_is_scipys(monkeypatch):
    import builtins
    real_import = builtins.__import__

    def no_edt(name, *args, **kwargs):
        if name == 'edt':
            raise ImportError('no edt here')
        return real_import(name, *args, **kwargs)
    mask = np.zeros((30, 40), bool)
    mask[3, 7] = mask[20, 33] = True
    monkeypatch.setattr(builtins, '__import__', no_edt)
    assert np.array_equal(occupancy.distance_to_true(mask),
                          distance_to_true_reference(mask))


def dense_segments_free(grid, p, q, step_cells=0.25):
    """Reference: sample each segment every quarter cell."""
    out = []
    for a, b in zip(p, q):
        n = int(np.ceil(np.linalg.norm(b - a) / (grid.resolution * step_cells))) + 2
        t = np.linspace(0.0, 1.0, n)[:, None]
        out.append(bool(grid.is_free(a + t * (b - a)).all()))
    return np.array(out)


def test_segments_agree_with_dense_reference():
    rng = np.random.default_rng(3)
    data = np.zeros((60, 80), np.int8)
    for _ in range(25):
        r, c = rng.integers(0, 55), rng.integers(0, 75)
        data[r:r + rng.integers(1, 6), c:c + rng.integers(1, 6)] = 100
    grid = OccupancyGrid(data, 0.05, (-1.0, 0.5, 0.0))
    xmin, ymin, xmax, ymax = grid.bounds()
    p = rng.uniform([xmin, ymin], [xmax, ymax], (3000, 2))
    q = p + rng.normal(0.0, 0.8, (3000, 2))
    exact = grid.segments_free(p, q)
    dense = dense_segments_free(grid, p, q)
    # The exact traversal may only be stricter than sampling (it sees cells the samples
    # skip); where it is stricter, a finer sampling must find the blocked cell.
    assert not (exact & ~dense).any()
    stricter = np.flatnonzero(~exact & dense)
    if len(stricter):
        fine = dense_segments_free(grid, p[stricter], q[stricter], step_cells=0.002)
        assert not fine.all()
    assert 0.2 < exact.mean() < 0.9


def test_segments_free_equals_its_plain_specification():
    """The piecewise box test gives exactly the whole-segment traversal's answer."""
    grid = OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml')).inflate(0.2)
    rng = np.random.default_rng(7)
    xmin, ymin, xmax, ymax = grid.bounds()
    for spread in (0.05, 0.5, 3.0, 20.0):  # [m] from within a cell to across the map
        p = rng.uniform([xmin, ymin], [xmax, ymax], (4000, 2))
        q = p + rng.normal(0.0, spread, (4000, 2))
        # Ends on grid lines and lattice corners, where rounding would show first.
        q[:500] = np.round(q[:500] / grid.resolution) * grid.resolution
        fast, plain = grid.segments_free(p, q), grid.segments_free_plain(p, q)
        assert np.array_equal(fast, plain), spread
        assert 0.0 < fast.mean() < 1.0


def test_segments_grazing_corners():
    data = np.zeros((4, 4), np.int8)
    data[1, 1] = 100  # cell (col 1, row 1) spans [1, 2) x [1, 2) in cell units
    grid = OccupancyGrid(data, 1.0, (0.0, 0.0, 0.0))
    p = np.array([[0.5, 0.5], [0.2, 0.99], [0.5, 2.5], [2.5, 0.5], [0.5, 1.5], [3.5, 0.2]])
    q = np.array([[3.5, 0.5], [0.99, 3.5], [3.5, 2.5], [2.5, 3.5], [3.5, 1.5], [0.2, 3.5]])
    got = grid.segments_free(p, q).tolist()
    assert got == [True, True, True, True, False, False]
    # Passing exactly through the obstacle's corner counts as touching it (conservative).
    assert not grid.segments_free([[0.0, 0.0]], [[3.0, 3.0]])[0]
    # Leaving the map is never free.
    assert not grid.segments_free([[0.5, 0.5]], [[5.0, 0.5]])[0]


def test_to_yaml_round_trip(tmp_path):
    grid = OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml'))
    back = OccupancyGrid.from_yaml(grid.to_yaml(str(tmp_path / 'copy.yaml')))
    np.testing.assert_array_equal(back.data, grid.data)
    assert back.resolution == grid.resolution and back.origin == grid.origin


# ---------------------------------------------------------------------- hostile files
def png_of_one_colour(path, width, height, value=254, rows=100):
    """Write a ``width`` x ``height`` 8-bit grey PNG of one value, fast and small.

    Each block of ``rows`` rows is deflated once and repeated (a full flush makes the
    blocks independent), so a 20000 x 20000 bomb takes ~1 s and ~440 KB.
    """
    def chunk(kind, data):
        return (struct.pack('>I', len(data)) + kind + data
                + struct.pack('>I', zlib.crc32(kind + data)))
    assert height % rows == 0
    block = (b'\x00' + bytes([value]) * width) * rows
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    comp.compress(block)
    comp.flush(zlib.Z_FULL_FLUSH)
    again = comp.compress(block) + comp.flush(zlib.Z_FULL_FLUSH)
    adler = 1
    for _ in range(height // rows):
        adler = zlib.adler32(block, adler)
    body = b'\x78\xda' + again * (height // rows) + comp.flush() + struct.pack('>I', adler)
    ihdr = struct.pack('>IIBBBBB', width, height, 8, 0, 0, 0, 0)
    Path(path).write_bytes(b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', ihdr) + chunk(b'IDAT', body)
                           + chunk(b'IEND', b''))
    return path


def map_yaml(tmp_path, image, name='m.yaml', **meta):
    doc = dict(image=image, resolution=0.05, origin=[0.0, 0.0, 0.0])
    doc.update(meta)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


ALIAS_BOMB = '''a: &a ["x", "x", "x", "x", "x", "x", "x", "x", "x"]
b: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]
c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]
d: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]
e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d]
f: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e]
g: &g [*f, *f, *f, *f, *f, *f, *f, *f, *f]
h: &h [*g, *g, *g, *g, *g, *g, *g, *g, *g]
i: &i [*h, *h, *h, *h, *h, *h, *h, *h, *h]
'''


def test_png_decompression_bomb_is_rejected_before_decoding(tmp_path):
    png_of_one_colour(tmp_path / 'bomb.png', 20000, 20000)
    assert (tmp_path / 'bomb.png').stat().st_size < 1_000_000
    t0 = time.perf_counter()
    with pytest.raises(MapLoadError, match='too large|cells'):
        OccupancyGrid.from_yaml(str(map_yaml(tmp_path, 'bomb.png')))
    assert time.perf_counter() - t0 < 2.0


def test_cell_limit_applies_to_png_and_pgm(tmp_path):
    png_of_one_colour(tmp_path / 'big.png', 1200, 1000)
    (tmp_path / 'big.pgm').write_bytes(b'P5\n1200 1000\n255\n' + bytes(1200 * 1000))
    small = MapLimits(max_cells=1_000_000)
    for image in ('big.png', 'big.pgm'):
        path = str(map_yaml(tmp_path, image))
        with pytest.raises(MapLoadError, match='1200 x 1000 = 1200000 cells, more than the '
                                               'limit of 1000000'):
            OccupancyGrid.from_yaml(path, small)
        assert OccupancyGrid.from_yaml(path).data.shape == (1000, 1200)
    # A PGM header may claim any size: the default limit stops it before any raster read.
    (tmp_path / 'huge.pgm').write_bytes(b'P5\n20000 20000\n255\n')
    with pytest.raises(MapLoadError, match='more than the limit of 100000000'):
        OccupancyGrid.from_yaml(str(map_yaml(tmp_path, 'huge.pgm')))
    with pytest.raises(MapLoadError, match='bytes, more than the limit'):
        OccupancyGrid.from_yaml(str(map_yaml(tmp_path, 'big.pgm')),
                                MapLimits(max_image_bytes=1000))


def test_decoding_does_not_build_float64_images(tmp_path):
    # 4 M cells: a float64 copy alone is 32 MB; the lean decoder needs a few bytes a cell.
    pixels = np.full((2000, 2000), 254, np.uint8)
    pixels[::7] = 0
    (tmp_path / 'm.pgm').write_bytes(b'P5\n2000 2000\n255\n' + pixels.tobytes())
    Image.fromarray(pixels).save(tmp_path / 'm.png')
    for image in ('m.pgm', 'm.png'):
        path = str(map_yaml(tmp_path, image, name=f'{image}.yaml'))
        tracemalloc.start()
        grid = OccupancyGrid.from_yaml(path)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert (grid.data == 100).sum() == (pixels == 0).sum()
        assert peak < 4 * pixels.size, (image, peak)


@pytest.mark.parametrize('text, message', [
    (ALIAS_BOMB + 'image: *i\nresolution: 0.05\norigin: [0, 0, 0]\n', 'alias bomb'),
    (ALIAS_BOMB + 'image: m.pgm\nmode: *i\nresolution: 0.05\norigin: [0, 0, 0]\n',
     'alias bomb'),
    ('image: ' + '[' * 5000 + ']' * 5000 + '\nresolution: 0.05\norigin: [0, 0, 0]\n',
     'nested deeper'),
    ('image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n' + '# pad\n' * 20000,
     'bytes, more than the limit'),
    ('image: [m.pgm]\nresolution: 0.05\norigin: [0, 0, 0]\n', 'image must be a file name'),
    ('image: m.pgm\nresolution: [0.05]\norigin: [0, 0, 0]\n', 'non-numeric'),
])
def test_hostile_yaml_is_rejected_quickly(tmp_path, text, message):
    (tmp_path / 'm.pgm').write_bytes(b'P5\n2 2\n255\n' + bytes(4))
    (tmp_path / 'm.yaml').write_text(text)
    t0 = time.perf_counter()
    with pytest.raises(MapLoadError, match=message):
        OccupancyGrid.from_yaml(str(tmp_path / 'm.yaml'))
    assert time.perf_counter() - t0 < 2.0


@pytest.mark.parametrize('field, value, message', [
    ('resolution', 1e-300, 'resolution must be > 0 and within'),
    ('resolution', 1e-30, 'resolution must be > 0 and within'),
    ('resolution', 1e9, 'resolution must be > 0 and within'),
    ('resolution', float('nan'), 'resolution must be > 0 and within'),
    ('origin', [1e300, 0.0, 0.0], 'origin'),
    ('origin', [0.0, float('inf'), 0.0], 'origin must be finite'),
])
def test_unusable_resolution_and_origin_are_rejected(tmp_path, field, value, message):
    (tmp_path / 'm.pgm').write_bytes(b'P5\n2 2\n255\n' + bytes(4))
    with pytest.raises(MapLoadError, match=message):
        OccupancyGrid.from_yaml(str(map_yaml(tmp_path, 'm.pgm', **{field: value})))


def test_grid_rejects_resolutions_that_break_float32_or_int64():
    for res in (1e-300, 1e-30, 0.0, -1.0, float('inf')):
        with pytest.raises(MapLoadError, match='resolution'):
            OccupancyGrid(np.zeros((4, 4), np.int8), res)
    # Every accepted resolution survives the message's float32 and the cell arithmetic.
    lo, hi = RESOLUTION_RANGE
    for res in (lo, 0.05, hi):
        assert np.float32(res) > 0
        grid = OccupancyGrid(np.zeros((4, 4), np.int8), res)
        far = [[1e300, -1e300], [1e15, 1e15]]
        with np.errstate(all='raise'):
            assert not grid.is_free(far).any()
            assert not grid.segments_free(far, [[0.0, 0.0], [0.0, 0.0]]).any()
    with pytest.raises(MapLoadError, match='spans'):
        OccupancyGrid(np.zeros((1, 20000), np.int8), hi)  # 2e7 m wide
