"""Camera GPS position and capture time read from EXIF at upload; a CSV wins."""

from __future__ import annotations

import datetime as dt
import io

from PIL import Image as PILImage

from app.images.exif import exif_metadata
from tests.app.conftest import Api


def exif_jpeg(
    *, lat: tuple[float, float, float] = (27, 22, 48.0), lat_ref: str = "S", when: str = ""
) -> bytes:
    image = PILImage.new("RGB", (64, 48), (30, 120, 60))
    exif = PILImage.Exif()
    gps = exif.get_ifd(0x8825)
    gps.update({1: lat_ref, 2: lat, 3: "E", 4: (153, 18, 0.0)})
    if when:
        exif.get_ifd(0x8769).update({0x9003: when, 0x9011: "+10:00"})
    out = io.BytesIO()
    image.save(out, format="JPEG", exif=exif)
    return out.getvalue()


def test_exif_position_and_time() -> None:
    found = exif_metadata(exif_jpeg(when="2024:06:12 09:30:00"))
    assert found["latitude"] == round(-(27 + 22 / 60 + 48 / 3600), 7)
    assert found["longitude"] == round(153 + 18 / 60, 7)
    assert found["taken_at"] == dt.datetime(2024, 6, 11, 23, 30, tzinfo=dt.UTC)
    # Out of range, missing or not an image: nothing, never an error.
    assert "latitude" not in exif_metadata(exif_jpeg(lat=(95, 0, 0.0)))
    assert exif_metadata(b"not an image") == {}
    plain = io.BytesIO()
    PILImage.new("RGB", (8, 8)).save(plain, format="JPEG")
    assert exif_metadata(plain.getvalue()) == {}


def test_upload_reads_exif_unless_the_csv_gives_the_value(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    files = [
        ("files", ("gps.jpg", exif_jpeg(when="2024:06:12 09:30:00"), "image/jpeg")),
        ("files", ("csv.jpg", exif_jpeg(lat=(10, 0, 0.0), lat_ref="N"), "image/jpeg")),
        ("metadata", ("m.csv", b"filename,latitude,longitude\ncsv.jpg,-20.5,150.25\n", "text/csv")),
    ]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=ann)
    assert out.status_code == 200, out.text
    items = api.client.get(f"/api/v1/projects/{pid}/images", headers=ann).json()["items"]
    by_name = {i["original_filename"]: i for i in items}
    gps = by_name["gps.jpg"]
    assert round(gps["latitude"], 4) == -27.38 and round(gps["longitude"], 2) == 153.3
    assert gps["taken_at"].startswith("2024-06-11T23:30")
    assert (by_name["csv.jpg"]["latitude"], by_name["csv.jpg"]["longitude"]) == (-20.5, 150.25)


def test_bulk_metadata_edit_validates_and_sets_only_given_fields(api: Api) -> None:
    ann = api.user("ann@example.org")
    pid = api.project(ann)["id"]
    files = [
        ("files", (f"b{i}.jpg", exif_jpeg(lat=(10 + i, 0, 0.0)), "image/jpeg")) for i in range(3)
    ]
    out = api.client.post(f"/api/v1/projects/{pid}/images", files=files, headers=ann)
    ids = [f["image_id"] for f in out.json()["files"]]
    url = f"/api/v1/projects/{pid}/images"
    body = {"image_ids": ids[:2], "site": "Reef flat", "depth": 3.5}
    out = api.client.patch(url, json=body, headers=ann)
    assert out.status_code == 200 and out.json() == {"updated": 2}, out.text
    for bad in (
        {"image_ids": ids, "latitude": 91},
        {"image_ids": ids, "longitude": -181},
        {"image_ids": ids},
        {"image_ids": [], "site": "x"},
        {"image_ids": ids, "taken_at": "yesterday"},
    ):
        assert api.client.patch(url, json=bad, headers=ann).status_code == 422, bad
    missing = api.client.patch(url, json={"image_ids": [ids[0], 99999], "site": "x"}, headers=ann)
    assert missing.status_code == 404 and "99999" in missing.text
    items = {i["id"]: i for i in api.client.get(url, headers=ann).json()["items"]}
    assert [items[i]["site"] for i in ids] == ["Reef flat", "Reef flat", None]
    assert items[ids[0]]["depth"] == 3.5
    assert items[ids[0]]["latitude"] == -10.0, "fields not given are kept"
    one = api.client.patch(f"/api/v1/images/{ids[2]}", json={"latitude": -95}, headers=ann)
    assert one.status_code == 422
