"""Run in Datumaro's own virtualenv (.cache/venv-datumaro, `make datumaro`) by tests/interop/test_cvat.py.

``python datumaro_cvat.py SRC OUT EDITS`` reads the CVAT XML files of folder SRC (with their frames in
SRC/images/) with Datumaro's CVAT importer, sets the attributes EDITS names on every box of a label (JSON:
``{"object": {"review": "accepted", "name": "apple"}}``), writes the dataset back with Datumaro's CVAT exporter
into OUT ("CVAT for images 1.1": with ``use_track`` it would keep the tracks but write no attributes), and
prints what it read as JSON: items, boxes per label, attribute names per label.
"""

import json
import sys
from collections import Counter


def main(src: str, out: str, edits: str) -> None:
    from datumaro.components.annotation import AnnotationType  # imported here: pytest collects this file too
    from datumaro.components.dataset import Dataset

    changes = json.loads(edits)
    dataset = Dataset.import_from(src, "cvat")
    labels = dataset.categories()[AnnotationType.label]
    boxes, attributes, edited = Counter(), {}, []
    for item in dataset:
        annotations = []
        for annotation in item.annotations:
            if annotation.type == AnnotationType.bbox:
                name = labels[annotation.label].name
                boxes[name] += 1
                attributes.setdefault(name, set()).update(k for k in annotation.attributes if k not in
                                                          ("occluded", "outside", "keyframe", "track_id"))
                annotation = annotation.wrap(attributes={**annotation.attributes, **changes.get(name, {})})
            annotations.append(annotation)
        edited.append(item.wrap(annotations=annotations))
    for item in edited:
        dataset.put(item)
    dataset.export(out, "cvat")
    print(json.dumps({"items": len(dataset), "boxes": dict(boxes),
                      "attributes": {k: sorted(v) for k, v in attributes.items()}}))


if __name__ == "__main__":
    main(*sys.argv[1:4])
