"""What the pair stages need of each image (`angtri.images.ImageCache`)."""
import numpy as np


def test_image_cache_keeps_the_most_recent_rows(tmp_path):
    # a worker's cache holds the images of the pairs in flight: rows, not
    # only bytes, bound it where the images are small
    from angtri import features
    from angtri.images import ImageCache
    from angtri.io import colmap, h5
    from tests.helpers import FIXTURES
    fx = FIXTURES / "multiview_fisheye"
    scene = colmap.read_model(fx / "model", points=False)
    paths = {k: fx / "images" / n for k, n in enumerate(scene.names)}
    with h5.FeatureStore(tmp_path / "features.h5", {"test": 1}) as store:
        features.extract(scene, ImageCache(scene, paths, store), store)
        cache = ImageCache(scene, paths, store, rows=2)
        for row in (0, 1, 0, 2, 3, 2):
            np.testing.assert_array_equal(cache.rays(row), cam_rays_of(scene, store, row))
            assert len(cache.rows) <= 2
        assert set(cache.rows) == {3, 2} and {k[1] for k in cache.items} == {3, 2}
        assert cache.bytes == sum(size for _, size in cache.items.values())
        unbounded = ImageCache(scene, paths, store)
        for row in range(scene.num_images):
            unbounded.features(row)
        assert len(unbounded.rows) == scene.num_images


def cam_rays_of(scene, store, row):
    from angtri.cameras import cam_rays
    return cam_rays(scene.camera(row), store.get(scene.names[row]).xy)
