"""SeaCLIP training on tiny synthetic surveys: it learns from cell labels, reviewed cells
override exactly their cells, and the CLI, fine-tuning and resumption work."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ml.bundle import load_bundle
from ml.cli import main as cli_main
from ml.datasets import scan_labelled_folder
from ml.errors import SeagrassError, TrainingCancelled, TrainingError
from ml.labels import CellLabel, read_cell_label_rows, read_cell_labels, write_cell_labels
from ml.metrics import classification_report
from ml.predictor import Predictor
from ml.synthetic import SyntheticSurvey, make_survey
from ml.training.checkpoint import checkpoint_path_for
from ml.training.runtime import torch_threads
from ml.training.seaclip import _match_labels, combine_labels, train_seaclip

ROWS, COLS = 4, 5
CLASSES = ("Background", "Strappy")
# One thread: the suite shares 2 cores with other processes (2-core build machines).
FAST = {
    "rows": ROWS,
    "cols": COLS,
    "patch_size": 32,
    "lr": 1e-3,
    "device": "cpu",
    "num_threads": 1,
}


@pytest.fixture(scope="module")
def learn_survey(tmp_path_factory: pytest.TempPathFactory) -> SyntheticSurvey:
    return make_survey(
        tmp_path_factory.mktemp("learn"),
        images=8,
        seed=1,
        rows=ROWS,
        cols=COLS,
        cell_size=(40, 32),
        classes=CLASSES,
    )


@pytest.fixture(scope="module")
def train_survey(tmp_path_factory: pytest.TempPathFactory) -> SyntheticSurvey:
    """Two images (one per class): enough for everything but learning."""
    return make_survey(
        tmp_path_factory.mktemp("train"),
        images=2,
        seed=1,
        rows=ROWS,
        cols=COLS,
        cell_size=(40, 32),
        classes=CLASSES,
    )


@pytest.fixture(scope="module")
def test_survey(tmp_path_factory: pytest.TempPathFactory) -> SyntheticSurvey:
    return make_survey(
        tmp_path_factory.mktemp("test"),
        images=6,
        seed=2,
        rows=ROWS,
        cols=COLS,
        cell_size=(40, 32),
        classes=CLASSES,
    )


def _scores(survey: SyntheticSurvey, predictor: Predictor | None) -> float:
    """Overall patch F1 on ``survey``: of the predictor, or of the naive baseline."""
    truth = read_cell_labels(survey.cells_csv, survey.classes)
    y_true: list[int] = []
    y_pred: list[int] = []
    for key in survey.image_keys:
        if predictor is None:
            predicted = [survey.classes.index(key.split("/")[0])] * (ROWS * COLS)
        else:
            predicted = predictor.predict(survey.root / key).labels.tolist()
        for index, label in enumerate(predicted):
            y_true.append(truth[key][divmod(index, COLS)])
            y_pred.append(int(label))
    return classification_report(y_true, y_pred, survey.classes).f1


def test_learns_from_cell_labels_and_beats_the_naive_baseline(
    learn_survey: SyntheticSurvey, test_survey: SyntheticSurvey, tmp_path: Path
) -> None:
    # The true cells stand in for CLIP's pseudo-labels: SeaCLIP must learn from them.
    out = tmp_path / "seaclip.pt"
    bundle = train_seaclip(
        learn_survey.root, pseudo_labels=learn_survey.cells_csv, out=out, epochs=6, **FAST
    )
    assert out.is_file() and not checkpoint_path_for(out).exists()
    saved = load_bundle(out, expected_classes=list(CLASSES))
    assert saved.meta.kind == "seaclip" and saved.meta.inference_path == "patch"
    assert (saved.meta.rows, saved.meta.cols, saved.meta.patch_size) == (ROWS, COLS, 32)
    provenance = saved.meta.provenance
    assert provenance["trainer"] == "seaclip" and provenance["epochs_run"] == 6
    assert provenance["patches"] == len(learn_survey.image_keys) * ROWS * COLS
    assert len(provenance["history"]) == 6 and provenance["data"]["fingerprint"]
    assert provenance["hyperparameters"]["batch_size"] == 32
    losses = [epoch["loss"] for epoch in provenance["history"]]
    assert losses[-1] < losses[0]
    del bundle
    with torch_threads(1):
        seaclip_f1 = _scores(test_survey, Predictor([saved], device="cpu", precision="fp32"))
    naive_f1 = _scores(test_survey, None)
    assert seaclip_f1 > naive_f1 + 0.05, (seaclip_f1, naive_f1)


def test_reviewed_cells_override_exactly_those_cells(train_survey: SyntheticSurvey) -> None:
    classes, records = scan_labelled_folder(train_survey.root)
    truth = read_cell_labels(train_survey.cells_csv, classes)
    pseudo, _ = _match_labels(truth, records, train_survey.root, ROWS, COLS, "pseudo")
    key = train_survey.image_keys[1]  # the Strappy image
    path = train_survey.root / key
    flipped = {cell: 1 - truth[key][cell] for cell in [(0, 0), (1, 2), (3, 4)]}
    same = {(2, 2): truth[key][(2, 2)]}
    reviewed, _ = _match_labels(
        {key: {**flipped, **same}}, records, train_survey.root, ROWS, COLS, "reviewed"
    )
    combined, changed = combine_labels(pseudo, reviewed)
    assert changed == 3
    differing = {
        (p, cell)
        for p, cells in combined.items()
        for cell, label in cells.items()
        if pseudo[p][cell] != label
    }
    assert differing == {(path, cell) for cell in flipped}
    assert all(combined[path][cell] == label for cell, label in flipped.items())


def test_cell_labels_change_the_training_targets(
    train_survey: SyntheticSurvey, tmp_path: Path
) -> None:
    rows = read_cell_label_rows(train_survey.cells_csv)
    key = train_survey.image_keys[0]  # a background image: all cells Background
    reviewed = [CellLabel(key, 0, col, "Strappy") for col in range(COLS)]
    cells_csv = write_cell_labels(tmp_path / "reviewed.csv", reviewed)
    before = sum(row.label == "Strappy" for row in rows)
    bundle = train_seaclip(
        train_survey.root,
        pseudo_labels=train_survey.cells_csv,
        cell_labels=cells_csv,
        out=tmp_path / "m.pt",
        epochs=1,
        **FAST,
    )
    provenance = bundle.meta.provenance
    assert provenance["cell_labels"]["cells"] == COLS
    assert provenance["cell_labels"]["changed"] == COLS
    assert provenance["label_counts"]["Strappy"] == before + COLS


def test_fine_tuning_and_init_from_a_bundle(train_survey: SyntheticSurvey, tmp_path: Path) -> None:
    first = tmp_path / "first.pt"
    train_seaclip(
        train_survey.root, pseudo_labels=train_survey.cells_csv, out=first, epochs=1, **FAST
    )
    tuned = train_seaclip(
        train_survey.root,
        pseudo_labels=train_survey.cells_csv,
        out=tmp_path / "tuned.pt",
        resume_from=first,
        epochs=1,
        **FAST,
    )
    hyper = tuned.meta.provenance["hyperparameters"]
    assert hyper["augment"] == "strong" and hyper["fine_tune"] is True
    assert tuned.meta.provenance["init_kind"] == "bundle:seaclip"
    # An encoder file (torchvision layout, as an ImageNet state dict would be).
    from torchvision.models import resnet18

    encoder = tmp_path / "resnet18.pt"
    torch.save(resnet18(weights=None).state_dict(), encoder)
    from_encoder = train_seaclip(
        train_survey.root,
        pseudo_labels=train_survey.cells_csv,
        out=tmp_path / "enc.pt",
        init=encoder,
        backbone="resnet18",
        epochs=1,
        augment="none",
        **FAST,
    )
    assert from_encoder.meta.provenance["init_kind"] == "encoder"
    # Two training photos are too few to say what is unlike them (ml.novelty needs 3).
    assert tuned.meta.features is None and from_encoder.meta.features is None


def test_the_bundle_summarises_its_training_photos(
    test_survey: SyntheticSurvey, tmp_path: Path
) -> None:
    bundle = train_seaclip(
        test_survey.root,
        pseudo_labels=test_survey.cells_csv,
        out=tmp_path / "m.pt",
        epochs=1,
        augment="none",
        **FAST,
    )
    features = load_bundle(tmp_path / "m.pt").meta.features
    assert features is not None and bundle.meta.features is not None
    assert features["images"] == len(test_survey.image_keys) >= 3
    assert features["mean"].shape == (1280,) and len(features["quantiles"]) == 101
    # A training photo sits among the training distances, not beyond them all.
    novelty = (
        Predictor([bundle], device="cpu", precision="fp32")
        .predict(test_survey.root / test_survey.image_keys[0])
        .novelty
    )
    assert novelty is not None and novelty["status"] in ("typical", "unusual")
    assert novelty["percentile"] is not None and novelty["percentile"] < 100.0


def test_interrupted_run_resumes_to_the_same_epoch_count(
    train_survey: SyntheticSurvey, tmp_path: Path
) -> None:
    out = tmp_path / "m.pt"

    def stop_after_first_epoch(progress: object) -> None:
        if getattr(progress, "message", "") == "epoch 1/2 done":
            raise TrainingCancelled("stopped")

    with pytest.raises(TrainingCancelled):
        train_seaclip(
            train_survey.root,
            pseudo_labels=train_survey.cells_csv,
            out=out,
            epochs=2,
            progress=stop_after_first_epoch,
            **FAST,
        )
    assert checkpoint_path_for(out).is_file() and not out.exists()
    bundle = train_seaclip(
        train_survey.root,
        pseudo_labels=train_survey.cells_csv,
        out=out,
        epochs=2,
        resume=True,
        **FAST,
    )
    assert bundle.meta.provenance["epochs_run"] == 2
    assert len(bundle.meta.provenance["history"]) == 2
    assert not checkpoint_path_for(out).exists()
    # Seeded CPU runs repeat: the resumed run ends where an uninterrupted one does.
    straight = train_seaclip(
        train_survey.root,
        pseudo_labels=train_survey.cells_csv,
        out=tmp_path / "straight.pt",
        epochs=2,
        **FAST,
    )
    resumed_state = bundle.model.state_dict()
    for key, value in straight.model.state_dict().items():
        assert torch.equal(value, resumed_state[key]), key


def test_cli_trains_and_reports(
    train_survey: SyntheticSurvey, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli.pt"
    code = cli_main(
        [
            "train",
            "seaclip",
            "--data",
            str(train_survey.root),
            "--pseudo-labels",
            str(train_survey.cells_csv),
            "--out",
            str(out),
            "--epochs",
            "1",
            "--patch-size",
            "32",
            "--rows",
            str(ROWS),
            "--cols",
            str(COLS),
            "--batch-size",
            "32",
            "--device",
            "cpu",
            "--threads",
            "1",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"saved {out}" in captured.out
    assert load_bundle(out).meta.kind == "seaclip"


def _bad_csv(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / f"{name}.csv"
    path.write_text("image,row,col,label\n" + body, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("missing", "--pseudo-labels file not found"),
        ("outside", "outside the 4 x 5 grid"),
        ("unknown", "unknown label 'Kelp'"),
        ("elsewhere", "none of the images"),
        ("epochs", "--epochs must be positive"),
        ("patch", "patch_size must be at least 32"),
        ("init", "init must be 'random', 'imagenet', an encoder file or a bundle"),
    ],
)
def test_cli_bad_input_gives_one_line(
    case: str,
    expected: str,
    train_survey: SyntheticSurvey,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    key = train_survey.image_keys[1]
    labels = {
        "missing": tmp_path / "missing.csv",
        "outside": _bad_csv(tmp_path, "outside", f"{key},9,0,Strappy\n"),
        "unknown": _bad_csv(tmp_path, "unknown", f"{key},0,0,Kelp\n"),
        "elsewhere": _bad_csv(tmp_path, "elsewhere", "Other/img_9.png,0,0,Strappy\n"),
    }.get(case, train_survey.cells_csv)
    extra = {
        "epochs": ["--epochs", "0"],
        "patch": ["--patch-size", "8"],
        "init": ["--init", str(tmp_path / "nope.pt")],
    }.get(case, [])
    out = tmp_path / "x.pt"
    code = cli_main(
        [
            "train",
            "seaclip",
            "--data",
            str(train_survey.root),
            "--pseudo-labels",
            str(labels),
            "--out",
            str(out),
            "--rows",
            str(ROWS),
            "--cols",
            str(COLS),
            "--epochs",
            "1",
            "--device",
            "cpu",
            "--threads",
            "1",
            *extra,
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert expected in err[-1] and err[-1].startswith("seagrass-ml: error:")
    assert not out.exists()


def test_library_rejects_bad_settings(train_survey: SyntheticSurvey, tmp_path: Path) -> None:
    common = {"pseudo_labels": train_survey.cells_csv, "out": tmp_path / "m.pt"}
    with pytest.raises(TrainingError, match="augment"):
        train_seaclip(train_survey.root, augment="wild", **common)
    with pytest.raises(TrainingError, match=r"validation is \(images folder, cells CSV\)"):
        train_seaclip(train_survey.root, validation=train_survey.root, **common)
    with pytest.raises(TrainingError, match=r"validation is \(images folder, cells CSV\)"):
        train_seaclip(train_survey.root, validation=(train_survey.root,), **common)
    with pytest.raises(TrainingError, match="class weights"):
        train_seaclip(train_survey.root, class_weights="1,2,3", **common)


def test_any_layout_with_a_class_list(train_survey: SyntheticSurvey, tmp_path: Path) -> None:
    # Global Wetlands: untagged photos in one folder, labels from CLIP alone.
    flat = tmp_path / "flat"
    flat.mkdir()
    rows = []
    for row in read_cell_label_rows(train_survey.cells_csv):
        name = row.image.replace("/", "_")
        if not (flat / name).exists():
            (flat / name).write_bytes((train_survey.root / row.image).read_bytes())
        rows.append(CellLabel(name, row.row, row.col, row.label))
    labels = write_cell_labels(tmp_path / "flat.csv", rows)
    bundle = train_seaclip(
        flat, pseudo_labels=labels, out=tmp_path / "m.pt", classes=CLASSES, epochs=1, **FAST
    )
    assert bundle.meta.classes == list(CLASSES)
    assert bundle.meta.provenance["patches"] == len(rows)
    with pytest.raises(SeagrassError, match="no class folders"):
        train_seaclip(flat, pseudo_labels=labels, out=tmp_path / "n.pt", epochs=1, **FAST)
