"""Browser uploads of body parameters: Anny JSON is parsed, SMPL / SMPL-X fits are kept as new files."""

import json

import numpy as np
import pytest

from refu.body.model import BodyParams
from refu_viewer.samples import uploaded_sample


def test_an_anny_body_json_is_parsed(tmp_path):
    body = json.dumps(BodyParams(shape={"age": 0.4}).to_dict()).encode()
    sample = uploaded_sample("a.png", b"img", body=body, upload_dir=tmp_path)
    assert isinstance(sample.body, BodyParams) and sample.body.shape == {"age": 0.4}
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("name", ["fit.npz", "fit.pkl", "fit.json"])
def test_smpl_fits_are_written_to_a_new_file(tmp_path, name):
    import io

    if name.endswith(".npz"):
        buf = io.BytesIO()
        np.savez(buf, betas=np.zeros(10), body_pose=np.zeros(63))
        content = buf.getvalue()
    elif name.endswith(".json"):
        content = json.dumps({"betas": [0.0] * 10, "body_pose": [0.0] * 63}).encode()
    else:
        content = b"\x80\x02}q\x00."  # an empty pickled dict
    mine = tmp_path / name
    mine.write_bytes(b"the user's own file")
    sample = uploaded_sample("a.png", b"img", body=content, body_name=name, upload_dir=tmp_path)
    assert sample.body.suffix == name[name.index("."):] and sample.body.parent == tmp_path
    assert sample.body.read_bytes() == content
    assert mine.read_bytes() == b"the user's own file"  # never overwritten


def test_bad_body_uploads_are_refused(tmp_path):
    with pytest.raises(ValueError, match="not JSON"):
        uploaded_sample("a.png", b"img", body=b"{nope", body_name="b.json", upload_dir=tmp_path)
    with pytest.raises(ValueError, match=r"\.npz"):
        uploaded_sample("a.png", b"img", body=b"x", body_name="b.txt", upload_dir=tmp_path)
    with pytest.raises(ValueError, match="empty"):
        uploaded_sample("a.png", b"", upload_dir=tmp_path)


def test_messages_about_uploads_use_the_file_names(tmp_path):
    from refu_viewer.jobs import describe_error

    sample = uploaded_sample("me.jpg", b"img", mask=b"m", mask_name="me_mask.png", body=b"\x80junk",
                             body_name="fit.pkl", upload_dir=tmp_path)
    copy = str(sample.body)
    err = ValueError(f"<bytes>: bad image\n<mask bytes>: bad mask;   {copy}: truncated")
    text = describe_error(err, sample.aliases)
    assert text == "me.jpg: bad image me_mask.png: bad mask; fit.pkl: truncated"
    assert describe_error(RuntimeError("two\nlines")) == "RuntimeError: two lines"
