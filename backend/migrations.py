"""The store's schema, as an ordered list of migrations (never edit a released one; append).

Conventions: names are ``snake_case``; times are ``TIMESTAMP`` in UTC; poses are
``cam_from_world`` as 12 doubles (row-major 3x4, OpenCV camera axes, metres); free-form,
stage-specific values go into ``JSON`` columns. DuckDB's foreign keys forbid updating referenced
rows, so relations are kept by the code (``backend.store``) instead of by constraints.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Migration:
    version: int
    description: str
    statements: tuple[str, ...]


MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "initial schema: sites, versions, frames, runs, detections, annotations, reviews", (
        """CREATE SEQUENCE site_ids START 1""",
        """CREATE TABLE sites (
            site_id INTEGER PRIMARY KEY DEFAULT nextval('site_ids'),
            name VARCHAR NOT NULL UNIQUE,
            created_at TIMESTAMP NOT NULL,
            description VARCHAR
        )""",
        """CREATE SEQUENCE version_ids START 1""",
        """CREATE TABLE versions (
            version_id INTEGER PRIMARY KEY DEFAULT nextval('version_ids'),
            site_id INTEGER NOT NULL,
            name VARCHAR NOT NULL,
            created_at TIMESTAMP NOT NULL,
            source VARCHAR NOT NULL,          -- the drive: absolute path of the video or folder
            source_kind VARCHAR NOT NULL CHECK (source_kind IN ('video', 'images')),
            status VARCHAR NOT NULL,          -- the last stage done, or 'failed: STAGE'
            UNIQUE (site_id, name)
        )""",
        """CREATE TABLE frames (
            version_id INTEGER NOT NULL,
            idx INTEGER NOT NULL,             -- 0-based, in drive order
            timestamp_s DOUBLE,               -- seconds from the start of the drive, NULL if unknown
            image_path VARCHAR NOT NULL,      -- relative to the version folder
            source_name VARCHAR NOT NULL,     -- file name in the source folder, or 'VIDEO@frame N'
            width INTEGER NOT NULL,
            height INTEGER NOT NULL,
            sharpness DOUBLE NOT NULL,        -- variance of the Laplacian at 320 px width
            registered BOOLEAN,               -- NULL until posed
            unregistered_reason VARCHAR,
            cam_from_world DOUBLE[12],
            camera_model VARCHAR,
            camera_params DOUBLE[],
            PRIMARY KEY (version_id, idx)
        )""",
        """CREATE SEQUENCE run_ids START 1""",
        """CREATE TABLE runs (
            run_id INTEGER PRIMARY KEY DEFAULT nextval('run_ids'),
            site VARCHAR NOT NULL,            -- names, so a failed first ingest is recorded too
            version VARCHAR NOT NULL,
            stage VARCHAR NOT NULL,
            status VARCHAR NOT NULL CHECK (status IN ('done', 'failed')),
            config JSON NOT NULL,             -- the resolved stage config
            packages JSON NOT NULL,           -- python + package versions
            started_at TIMESTAMP NOT NULL,
            ended_at TIMESTAMP NOT NULL,
            error VARCHAR,
            summary JSON                      -- stage-specific figures (counts, timings, skips)
        )""",
        """CREATE TABLE detections (
            version_id INTEGER NOT NULL,
            frame_idx INTEGER NOT NULL,
            module VARCHAR NOT NULL,          -- e.g. floor, vp, gap, dispersion, depth, fused
            run_id INTEGER NOT NULL,
            verdict BOOLEAN,                  -- obstacle verdict where the module gives one
            feature DOUBLE,                   -- the module's scalar feature
            "values" JSON,                    -- every other intermediate value
            artifact VARCHAR,                 -- a file (mask, overlay) relative to the version folder
            PRIMARY KEY (version_id, frame_idx, module)
        )""",
        """CREATE TABLE annotations (
            annotation_id VARCHAR PRIMARY KEY,  -- uuid4
            version_id INTEGER NOT NULL,
            kind VARCHAR NOT NULL CHECK (kind IN ('polyline', 'polygon', 'freehand', 'measurement')),
            points JSON NOT NULL,             -- [[x, y, z], ...] world frame, metres
            title VARCHAR NOT NULL,
            note VARCHAR,
            status VARCHAR NOT NULL CHECK (status IN ('open', 'in progress', 'resolved')),
            category VARCHAR,
            author VARCHAR NOT NULL,
            camera JSON,                      -- the view it was drawn from
            created_at TIMESTAMP NOT NULL,
            updated_at TIMESTAMP NOT NULL,
            deleted_at TIMESTAMP
        )""",
        """CREATE SEQUENCE review_ids START 1""",
        """CREATE TABLE reviews (
            review_id INTEGER PRIMARY KEY DEFAULT nextval('review_ids'),
            version_id INTEGER NOT NULL,
            frame_idx INTEGER NOT NULL,
            verdict VARCHAR NOT NULL CHECK (verdict IN ('true_positive', 'false_positive', 'wrong_label')),
            author VARCHAR NOT NULL,
            note VARCHAR,
            created_at TIMESTAMP NOT NULL
        )""",
    )),
)

MIGRATIONS += (
    Migration(2, "pose stage: reconstructions, sparse points and their tracks, per-frame reprojection error", (
        """CREATE TABLE reconstructions (
            version_id INTEGER PRIMARY KEY,
            run_id INTEGER NOT NULL,
            camera_model VARCHAR NOT NULL,
            camera_params DOUBLE[] NOT NULL,
            width INTEGER NOT NULL,
            height INTEGER NOT NULL,
            frames INTEGER NOT NULL,
            registered INTEGER NOT NULL,
            points INTEGER NOT NULL,
            mean_reproj_error_px DOUBLE,
            world_from_sfm DOUBLE[16] NOT NULL,  -- row-major similarity, SfM frame -> world
            alignment JSON NOT NULL,          -- scale, its source and uncertainty, up source, floor
            other_models JSON NOT NULL        -- smaller models the mapper also built (dropped)
        )""",
        """CREATE TABLE sparse_points (
            version_id INTEGER NOT NULL,
            point_id INTEGER NOT NULL,
            x DOUBLE NOT NULL, y DOUBLE NOT NULL, z DOUBLE NOT NULL,   -- world frame, metres
            r UTINYINT NOT NULL, g UTINYINT NOT NULL, b UTINYINT NOT NULL,
            error_px DOUBLE NOT NULL,         -- mean reprojection error
            track_length INTEGER NOT NULL,
            PRIMARY KEY (version_id, point_id)
        )""",
        """CREATE TABLE point_tracks (         -- which frames saw each point, and where
            version_id INTEGER NOT NULL,
            point_id INTEGER NOT NULL,
            frame_idx INTEGER NOT NULL,
            u REAL NOT NULL, v REAL NOT NULL  -- pixels, COLMAP convention (centres at +0.5)
        )""",
        "ALTER TABLE frames ADD COLUMN reproj_error_px DOUBLE",
        "ALTER TABLE frames ADD COLUMN num_points INTEGER",
    )),
)

MIGRATIONS += (
    Migration(3, "depth and fuse stages: per-frame depth maps, the fused map of a version", (
        """CREATE TABLE depth_maps (
            version_id INTEGER NOT NULL,
            frame_idx INTEGER NOT NULL,
            run_id INTEGER NOT NULL,
            depth_path VARCHAR NOT NULL,      -- uint16 steps of depth_unit, 0 = unknown; relative to the version folder
            depth_unit DOUBLE NOT NULL,       -- scene units per step: 0.001 (mm) for metric maps
            confidence_path VARCHAR NOT NULL, -- uint8, confidence x 255
            width INTEGER NOT NULL,
            height INTEGER NOT NULL,
            K DOUBLE[9] NOT NULL,             -- intrinsics at this size, row-major
            valid_fraction DOUBLE NOT NULL,
            median_m DOUBLE,
            PRIMARY KEY (version_id, frame_idx)
        )""",
        """CREATE TABLE maps (
            version_id INTEGER PRIMARY KEY,
            run_id INTEGER NOT NULL,
            voxel_m DOUBLE NOT NULL,
            trunc_m DOUBLE NOT NULL,
            frames INTEGER NOT NULL,          -- frames integrated
            vertices INTEGER NOT NULL,
            faces INTEGER NOT NULL,
            points INTEGER NOT NULL,
            mesh_path VARCHAR NOT NULL,       -- PLY with label and confidence per vertex
            cloud_path VARCHAR NOT NULL,      -- PLY with label and confidence per point (the mesh's vertices)
            seen_path VARCHAR NOT NULL,       -- npz: the frames that saw each vertex / point (CSR ptr, frames)
            labels JSON NOT NULL,             -- label name -> vertex count
            summary JSON NOT NULL             -- timings and settings
        )""",
    )),
)

MIGRATIONS += (
    Migration(4, "compare stage: registrations of version pairs, their change objects; annotations of a comparison", (
        """CREATE TABLE comparisons (
            version_a INTEGER NOT NULL,       -- the reference: B is brought into A's world frame
            version_b INTEGER NOT NULL,
            run_id INTEGER NOT NULL,
            status VARCHAR NOT NULL CHECK (status IN ('registered', 'refused')),
            a_from_b DOUBLE[16] NOT NULL,     -- row-major rigid transform, metres
            inlier_share DOUBLE NOT NULL,
            residual_m DOUBLE,
            reason VARCHAR,                   -- why the registration was refused
            states_path VARCHAR,              -- npz of per-point states, relative to B's version folder
            registration JSON NOT NULL,       -- every figure of the registration
            summary JSON NOT NULL,            -- counts, timings
            PRIMARY KEY (version_a, version_b)
        )""",
        """CREATE TABLE change_objects (
            version_a INTEGER NOT NULL,
            version_b INTEGER NOT NULL,
            change_id INTEGER NOT NULL,       -- 1, 2, ... by volume, largest first
            kind VARCHAR NOT NULL CHECK (kind IN ('added', 'removed', 'moved')),
            label VARCHAR NOT NULL,
            box_min DOUBLE[3] NOT NULL,       -- A's world frame, metres (moved: the new place)
            box_max DOUBLE[3] NOT NULL,
            from_min DOUBLE[3],               -- moved: where it was
            from_max DOUBLE[3],
            distance_m DOUBLE,                -- moved: how far
            volume_m3 DOUBLE NOT NULL,
            points INTEGER NOT NULL,
            frames_a INTEGER[] NOT NULL,      -- frames of A / B that show it best, best first
            frames_b INTEGER[] NOT NULL,
            outline JSON NOT NULL,            -- [[x, y], ...] footprint, counter-clockwise
            PRIMARY KEY (version_a, version_b, change_id)
        )""",
        # Annotations get the other version of a comparison, the change they mark, a kind for
        # notes without a drawing (BCF topics), and what a BCF import carried that mapreview
        # does not model (kept for the next export). The kind's CHECK changes, so the table is
        # rebuilt.
        """CREATE TABLE annotations_v4 (
            annotation_id VARCHAR PRIMARY KEY,
            version_id INTEGER NOT NULL,
            kind VARCHAR NOT NULL CHECK (kind IN ('polyline', 'polygon', 'freehand', 'measurement', 'note')),
            points JSON NOT NULL,
            title VARCHAR NOT NULL,
            note VARCHAR,
            status VARCHAR NOT NULL,
            category VARCHAR,
            author VARCHAR NOT NULL,
            camera JSON,
            created_at TIMESTAMP NOT NULL,
            updated_at TIMESTAMP NOT NULL,
            deleted_at TIMESTAMP,
            compare_version VARCHAR,          -- the other version when drawn in a comparison
            change_id INTEGER,                -- the change object it marks
            bcf JSON                          -- BCF fields kept from an import (comments, viewpoints, ...)
        )""",
        """INSERT INTO annotations_v4 SELECT annotation_id, version_id, kind, points, title, note, status, category,
            author, camera, created_at, updated_at, deleted_at, NULL, NULL, NULL FROM annotations""",
        "DROP TABLE annotations",
        "ALTER TABLE annotations_v4 RENAME TO annotations",
    )),
)

MIGRATIONS += (
    Migration(5, "reviews fit the verdict: correct free frames and missed obstacles, and the verdict reviewed", (
        # A review judges the frame's fused obstacle verdict as it was: ``true_positive`` /
        # ``false_positive`` of an obstacle verdict, ``true_negative`` / ``false_negative`` (a
        # missed obstacle) of a free one, ``wrong_label`` of either. The CHECK changes, so the
        # table is rebuilt (its ids kept).
        """CREATE TABLE reviews_v5 (
            review_id INTEGER PRIMARY KEY DEFAULT nextval('review_ids'),
            version_id INTEGER NOT NULL,
            frame_idx INTEGER NOT NULL,
            verdict VARCHAR NOT NULL CHECK (verdict IN ('true_positive', 'false_positive', 'true_negative',
                                                        'false_negative', 'wrong_label')),
            author VARCHAR NOT NULL,
            note VARCHAR,
            created_at TIMESTAMP NOT NULL,
            reviewed_obstacle BOOLEAN         -- the fused verdict reviewed (NULL: stored before schema 5)
        )""",
        """INSERT INTO reviews_v5 SELECT review_id, version_id, frame_idx, verdict, author, note, created_at, NULL
            FROM reviews""",
        "DROP TABLE reviews",
        "ALTER TABLE reviews_v5 RENAME TO reviews",
    )),
    Migration(6, "annotations carry a revision: an edit made on an older one is refused, not lost", (
        # 1 when created, one more with each save or deletion (backend.review.save_annotation).
        "ALTER TABLE annotations ADD COLUMN revision INTEGER DEFAULT 1",
        "UPDATE annotations SET revision = 1",
    )),
    Migration(7, "annotations name who changed them last, apart from who wrote them", (
        # NULL: not changed since it was written (or changed before schema 7), i.e. by its author.
        "ALTER TABLE annotations ADD COLUMN updated_by VARCHAR",
    )),
    Migration(8, "the files each run made, with their sizes and checksums (backend.artifacts)", (
        """CREATE TABLE artifacts (
            run_id INTEGER NOT NULL,
            path VARCHAR NOT NULL,            -- relative to the version folder
            size BIGINT NOT NULL,             -- bytes
            sha256 VARCHAR NOT NULL,          -- hex
            PRIMARY KEY (run_id, path)
        )""",
    )),
)

LATEST = MIGRATIONS[-1].version
