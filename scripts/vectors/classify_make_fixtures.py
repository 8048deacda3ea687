#!/usr/bin/env python3
"""Export the classification test photos and the onnxruntime reference results.

Writes into tests/fixtures/classify/ (run from anywhere; paths are relative to the repo root):

* chelsea.png, coffee.png            scikit-image's bundled photos, exported losslessly as PNG
                                     (PNG, not JPEG, so every decoder sees the same RGB bytes).
* <name>_ref224.png                  reference preprocessing of the whole photo, as uint8 RGB:
                                     PIL resize shorter side to 256 (BILINEAR, which antialiases
                                     when shrinking), centre crop 224 (torchvision's rounding).
* <name>_crop_ref224.png             PIL resize of one fixed box (`CROP_BOXES`) straight to
                                     224 x 224 (box-resample, the same as our region crops).
* reference_logits.json              onnxruntime logits (1000 per photo) and top-5 of the fp32
                                     model on the normalised ref224 tensors, run as one batch.
* wrong_input_shape.onnx             a tiny valid ONNX classifier whose input is [1, 3, 64, 64]
                                     (written with the `onnx` package), for load-time errors.

Needs: numpy, Pillow, scikit-image, onnxruntime, onnx (pip install onnx).
"""
import hashlib
import json
import pathlib

import numpy as np
import onnxruntime as ort
import skimage
import skimage.data
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "tests" / "fixtures" / "classify"
MODEL = ROOT / "models" / "mobilenet_v2_imagenet1k_v1.onnx"
LABELS = ROOT / "models" / "imagenet1k_labels.txt"
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
# (left, top, right, bottom) in pixels of the original photo.
CROP_BOXES = {"chelsea": (60, 10, 290, 240), "coffee": (150, 40, 470, 360)}


def ref224(img: Image.Image) -> Image.Image:
    w, h = img.size
    short, long = min(w, h), max(w, h)
    new_long = int(256 * long / short)
    size = (256, new_long) if w <= h else (new_long, 256)
    img = img.resize(size, Image.BILINEAR)
    w, h = img.size
    top = int(round((h - 224) / 2.0))
    left = int(round((w - 224) / 2.0))
    return img.crop((left, top, left + 224, top + 224))


def to_tensor(img: Image.Image) -> np.ndarray:
    x = np.asarray(img, dtype=np.float32) / 255.0
    x = (x - MEAN) / STD
    return x.transpose(2, 0, 1)


def write_wrong_shape_model(path: pathlib.Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    rng = np.random.default_rng(6)
    w = rng.standard_normal((3, 1000)).astype(np.float32)
    b = np.zeros(1000, dtype=np.float32)
    graph = helper.make_graph(
        [
            helper.make_node("GlobalAveragePool", ["input"], ["pooled"]),
            helper.make_node("Flatten", ["pooled"], ["flat"], axis=1),
            helper.make_node("Gemm", ["flat", "w", "b"], ["logits"]),
        ],
        "wrong_input_shape",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 1000])],
        [
            helper.make_tensor("w", TensorProto.FLOAT, w.shape, w.tobytes(), raw=True),
            helper.make_tensor("b", TensorProto.FLOAT, b.shape, b.tobytes(), raw=True),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    labels = LABELS.read_text().splitlines()
    tensors, records = [], []
    for name in ["chelsea", "coffee"]:
        photo = getattr(skimage.data, name)()
        Image.fromarray(photo).save(OUT / f"{name}.png", optimize=True)
        img = Image.open(OUT / f"{name}.png").convert("RGB")
        r = ref224(img)
        r.save(OUT / f"{name}_ref224.png")
        img.resize((224, 224), Image.BILINEAR, box=CROP_BOXES[name]).save(
            OUT / f"{name}_crop_ref224.png"
        )
        tensors.append(to_tensor(r))
        records.append({"name": name, "photo": f"{name}.png", "ref224": f"{name}_ref224.png",
                        "crop_box_ltrb_px": list(CROP_BOXES[name]),
                        "crop_ref224": f"{name}_crop_ref224.png",
                        "photo_width_px": img.size[0], "photo_height_px": img.size[1]})
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(MODEL), opts, providers=["CPUExecutionProvider"])
    logits = sess.run(["logits"], {"input": np.stack(tensors)})[0].astype(np.float64)
    for rec, lg in zip(records, logits):
        p = np.exp(lg - lg.max())
        p /= p.sum()
        top = np.argsort(-lg, kind="stable")[:5]
        rec["top5"] = [{"class_index": int(i), "label": labels[i], "probability": round(float(p[i]), 6)}
                       for i in top]
        rec["logits"] = [round(float(v), 6) for v in lg]
    doc = {
        "generator": "scripts/vectors/classify_make_fixtures.py",
        "model": MODEL.name,
        "model_sha256": hashlib.sha256(MODEL.read_bytes()).hexdigest(),
        "onnxruntime": ort.__version__,
        "scikit_image": skimage.__version__,
        "pillow": Image.__version__ if hasattr(Image, "__version__") else "",
        "input": "normalised <name>_ref224.png, NCHW RGB, (x/255 - mean)/std, one batch of 2",
        "images": records,
    }
    (OUT / "reference_logits.json").write_text(json.dumps(doc, indent=1) + "\n")
    write_wrong_shape_model(OUT / "wrong_input_shape.onnx")
    for rec in records:
        print(rec["name"], [(t["class_index"], t["label"], t["probability"]) for t in rec["top5"]])


if __name__ == "__main__":
    main()
