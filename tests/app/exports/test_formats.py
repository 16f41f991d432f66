"""Export formats over plain records: columns, label resolution, cover, COCO, GeoJSON."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import pytest
from pycocotools.coco import COCO

from app.exports.formats import (
    ExportImage,
    ExportPrediction,
    ExportProject,
    ImageRecord,
    ReviewedCell,
    cells_csv,
    coco_json,
    coralnet_csv,
    cover_per_image_csv,
    cover_per_site_csv,
    geojson,
    image_labels_csv,
)
from app.exports.registry import EXPORTS
from ml.classes import ALL_SEAGRASS

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
PROJECT = ExportProject(id=1, name="Moreton Bay", classes=CLASSES, rows=2, cols=2)


def _probs(*labels: int) -> list[list[float]]:
    out = []
    for label in labels:
        row = [0.1, 0.1, 0.1, 0.1]
        row[label] = 0.7
        out.append(row)
    return out


def _records() -> list[ImageRecord]:
    # a: 101x50 (uneven split), reviewed top-left as Strappy, predicted elsewhere.
    a = ImageRecord(
        image=ExportImage(
            1, "a.jpg", 101, 50, site="North", latitude=-27.4, longitude=153.2, image_label=3
        ),
        reviewed={(0, 0): ReviewedCell(label=3)},
        prediction=ExportPrediction("seafeats-v2", _probs(0, 1, 1, 0)),
    )
    # b: fully reviewed, no prediction, no coordinates.
    b = ImageRecord(
        image=ExportImage(2, "b.jpg", 40, 40, site="North"),
        reviewed={(r, c): ReviewedCell(label=2) for r in range(2) for c in range(2)},
    )
    # c: nothing at all, a hostile file name, no site.
    c = ImageRecord(image=ExportImage(3, "=HYPERLINK(evil).jpg", 20, 20))
    return [a, b, c]


def _csv(chunks: object) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO("".join(chunks))))  # type: ignore[arg-type]


def test_cells_csv_resolves_reviewed_then_predicted() -> None:
    rows = _csv(cells_csv(PROJECT, _records()))
    assert list(rows[0]) == [
        "image_id", "image", "row", "col", "x_px", "y_px", "w_px", "h_px", "label", "source",
        "model_version", "prob_Background", "prob_Ferny", "prob_Rounded", "prob_Strappy",
    ]  # fmt: skip
    assert len(rows) == 12
    a = rows[:4]
    assert [(r["row"], r["col"], r["x_px"], r["y_px"], r["w_px"], r["h_px"]) for r in a] == [
        ("0", "0", "0", "0", "51", "25"),
        ("0", "1", "51", "0", "50", "25"),
        ("1", "0", "0", "25", "51", "25"),
        ("1", "1", "51", "25", "50", "25"),
    ]
    assert [(r["label"], r["source"], r["model_version"]) for r in a] == [
        ("Strappy", "human", ""),
        ("Ferny", "model", "seafeats-v2"),
        ("Ferny", "model", "seafeats-v2"),
        ("Background", "model", "seafeats-v2"),
    ]
    assert float(a[1]["prob_Ferny"]) == pytest.approx(0.7)
    assert a[0]["prob_Background"] == "0.7"  # the prediction is kept next to the review
    assert {r["label"] for r in rows[4:8]} == {"Rounded"}
    assert rows[4]["prob_Ferny"] == ""
    c = rows[8:]
    assert all(r["label"] == "" and r["source"] == "" for r in c)
    # Formula-looking text is quoted so spreadsheets do not run it.
    assert c[0]["image"] == "'=HYPERLINK(evil).jpg"


def test_prediction_on_another_grid_is_ignored() -> None:
    record = ImageRecord(
        image=ExportImage(9, "z.jpg", 10, 10),
        prediction=ExportPrediction("old", _probs(1, 1, 1)),  # 3 cells, grid has 4
    )
    rows = _csv(cells_csv(PROJECT, [record]))
    assert all(r["label"] == "" for r in rows)


def test_image_smaller_than_the_grid_has_no_cells() -> None:
    project = ExportProject(id=1, name="p", classes=CLASSES, rows=5, cols=8)
    tiny = ImageRecord(image=ExportImage(5, "tiny.jpg", 4, 3, latitude=1.0, longitude=2.0))
    for fmt in EXPORTS.values():
        text = "".join(fmt.render(project, [tiny]))
        assert text
    assert len(_csv(cells_csv(project, [tiny]))) == 0
    rows = _csv(cover_per_image_csv(project, [tiny]))
    assert rows[0]["source"] == "none" and rows[0]["cells_total"] == "0"
    data = json.loads("".join(coco_json(project, [tiny])))
    assert len(data["images"]) == 1 and data["annotations"] == []


def test_image_labels_csv() -> None:
    rows = _csv(image_labels_csv(PROJECT, _records()))
    assert [(r["image"], r["label"], r["site"]) for r in rows] == [
        ("a.jpg", "Strappy", "North"),
        ("b.jpg", "", "North"),
        ("'=HYPERLINK(evil).jpg", "", ""),
    ]
    assert float(rows[0]["latitude"]) == -27.4
    assert rows[1]["latitude"] == ""


def test_cover_per_image_counts_cells_and_says_its_source() -> None:
    rows = _csv(cover_per_image_csv(PROJECT, _records()))
    a, b, c = rows
    assert a["source"] == "reviewed+prediction"
    assert (a["cells_reviewed"], a["cells_labelled"], a["cells_total"]) == ("1", "4", "4")
    assert a["model_version"] == "seafeats-v2"
    # Cells count equally (as in ml.metrics.percent_cover): 1 Strappy, 2 Ferny, 1 Bg.
    assert float(a["cover_pct_Strappy"]) == 25.0
    assert float(a["cover_pct_Ferny"]) == 50.0
    assert float(a["cover_pct_Background"]) == 25.0
    assert sum(float(a[f"cover_pct_{n}"]) for n in CLASSES) == pytest.approx(100, abs=1e-3)
    assert b["source"] == "reviewed" and float(b["cover_pct_Rounded"]) == 100.0
    assert b["model_version"] == ""
    assert c["source"] == "none" and c["cover_pct_Background"] == ""
    # The image tag, the position and the prediction's uncertainty come along.
    assert (a["image_label"], b["image_label"]) == ("Strappy", "")
    assert (float(a["latitude"]), float(a["longitude"])) == (-27.4, 153.2)
    assert b["latitude"] == "" and b["uncertainty"] == ""
    cell = [0.1, 0.1, 0.1, 0.7]
    expected = -sum(p * math.log(p) for p in cell) / math.log(4)
    assert float(a["uncertainty"]) == pytest.approx(expected, abs=1e-4)


def test_cover_per_site_means_labelled_images() -> None:
    rows = _csv(cover_per_site_csv(PROJECT, _records()))
    assert [r["site"] for r in rows] == ["", "North"]
    unsited, north = rows
    assert (unsited["images"], unsited["images_labelled"], unsited["source"]) == ("1", "0", "none")
    assert unsited["cover_pct_Ferny"] == ""
    assert (north["images"], north["images_labelled"]) == ("2", "2")
    assert (north["images_reviewed"], north["images_mixed"]) == ("1", "1")
    assert north["source"] == "reviewed+prediction"
    expected_rounded = (0 + 100) / 2
    assert float(north["cover_pct_Rounded"]) == pytest.approx(expected_rounded)
    assert sum(float(north[f"cover_pct_{n}"]) for n in CLASSES) == pytest.approx(100, abs=1e-3)


def test_coralnet_points_are_cell_centres() -> None:
    rows = _csv(coralnet_csv(PROJECT, _records()))
    assert list(rows[0]) == ["Name", "Row", "Column", "Label"]
    a = [r for r in rows if r["Name"] == "a.jpg"]
    assert [(r["Row"], r["Column"], r["Label"]) for r in a] == [
        ("12", "25", "Strappy"),
        ("12", "76", "Ferny"),
        ("37", "25", "Ferny"),
        ("37", "76", "Background"),
    ]
    assert len(rows) == 8  # the unlabelled image has no points


def test_coco_loads_in_pycocotools(tmp_path: Path) -> None:
    text = "".join(coco_json(PROJECT, _records()))
    path = tmp_path / "coco.json"
    path.write_text(text)
    coco = COCO(str(path))
    assert [c["name"] for c in coco.loadCats(coco.getCatIds())] == CLASSES
    assert sorted(coco.getImgIds()) == [1, 2, 3]
    anns = coco.loadAnns(coco.getAnnIds(imgIds=[1]))
    assert len(anns) == 4
    strappy = coco.getCatIds(catNms=["Strappy"])[0]
    first = next(a for a in anns if a["attributes"]["row"] == 0 and a["attributes"]["col"] == 0)
    assert first["category_id"] == strappy
    assert first["bbox"] == [0, 0, 51, 25] and first["area"] == 51 * 25
    assert first["segmentation"] == [[0, 0, 51, 0, 51, 25, 0, 25]]
    # The polygon rasterises to exactly its cell.
    mask = coco.annToMask(first)
    assert mask.shape == (50, 101)
    assert mask[:25, :51].all() and mask.sum() == 51 * 25
    model_ann = next(a for a in anns if a["attributes"]["source"] == "model")
    assert model_ann["score"] == pytest.approx(0.7)
    assert coco.getAnnIds(imgIds=[3]) == []
    assert len(coco.getAnnIds(imgIds=[2], catIds=coco.getCatIds(catNms=["Rounded"]))) == 4


def test_coco_with_no_images_is_valid_json() -> None:
    data = json.loads("".join(coco_json(PROJECT, [])))
    assert data["images"] == [] and data["annotations"] == []
    assert len(data["categories"]) == 4


def test_geojson_points_with_cover() -> None:
    data = json.loads("".join(geojson(PROJECT, _records())))
    assert data["type"] == "FeatureCollection"
    assert len(data["features"]) == 1  # only a.jpg has coordinates
    feature = data["features"][0]
    assert feature["geometry"] == {"type": "Point", "coordinates": [153.2, -27.4]}
    props = feature["properties"]
    assert props["image"] == "a.jpg" and props["image_label"] == "Strappy"
    assert props["source"] == "reviewed+prediction"
    assert sum(props[f"cover_pct_{n}"] for n in CLASSES) == pytest.approx(100, abs=1e-2)


def test_export_registry_names_every_format() -> None:
    assert set(EXPORTS) == {
        "cells", "image-labels", "cover-images", "cover-sites", "cover-surveys",
        "cover-levels", "coco", "coralnet", "geojson",
    }  # fmt: skip
    for fmt in EXPORTS.values():
        assert "".join(fmt.render(PROJECT, []))  # a header or an empty collection


DOCS = Path(__file__).resolve().parents[3] / "docs" / "exports.md"


def _documented_columns() -> dict[str, dict[str, str]]:
    """docs/exports.md's column tables: export kind -> column -> unit."""
    tables: dict[str, dict[str, str]] = {}
    kind = ""
    for text in DOCS.read_text().splitlines():
        if text.startswith("## "):
            kind = text[3:].split(" ", 1)[0]
        elif kind and text.startswith("| `"):
            cells = [c.strip() for c in text.strip("|").split("|")]
            tables.setdefault(kind, {})[cells[0].strip("`")] = cells[-1]
    return tables


@pytest.mark.parametrize(
    "kind",
    ["cover-images", "cover-sites", "cover-surveys", "cover-levels", "cells", "image-labels"],
)
def test_every_csv_column_is_documented_with_its_unit(kind: str) -> None:
    header = next(csv.reader(io.StringIO("".join(EXPORTS[kind].render(PROJECT, [])))))
    documented = _documented_columns()[kind]
    for column in header:
        generic = column
        # Groups of classes (All seagrass) are documented under <class> as classes are.
        for name in [*CLASSES, ALL_SEAGRASS]:
            if column.endswith(f"_{name}"):
                generic = column.removesuffix(name) + "<class>"
        assert generic in documented, f"{kind}: {column} is not in docs/exports.md"
        assert documented[generic], f"{kind}: {column} has no unit in docs/exports.md"


def test_percent_and_pixel_columns_say_so() -> None:
    images = next(csv.reader(io.StringIO("".join(cover_per_image_csv(PROJECT, [])))))
    sites = next(csv.reader(io.StringIO("".join(cover_per_site_csv(PROJECT, [])))))
    cells = next(csv.reader(io.StringIO("".join(cells_csv(PROJECT, [])))))
    for header in (images, sites):
        assert "unclassified_pct" in header and "unclassified_share" not in header
        assert [f"cover_pct_{n}" for n in CLASSES] == [c for c in header if c.startswith("cover")]
    assert {"x_px", "y_px", "w_px", "h_px"} <= set(cells)
    props = json.loads("".join(geojson(PROJECT, _records())))["features"][0]["properties"]
    assert "unclassified_pct" in props and "cover_pct_Strappy" in props
