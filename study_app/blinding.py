"""The server secret that keeps the method of every image from participants.

A participant who reads the API, the study file (often published) and the
source code must not be able to tell which method made an image.  Three
things would tell it without a secret, and each is keyed with the
*blinding key*, 32 random bytes kept in the instance folder
(``<instance>/blinding.key``, created at the first start, mode 0600):

* the participant's seed (positions of Part 1, every seeded draw) and the
  Part 2 method order (:mod:`study_app.design`);
* the image URLs, ``/s/<slug>/img/<participant>/<tag>`` with ``tag`` an HMAC
  of the participant and the image id, so that one participant's URLs say
  nothing about another's (no pooling of labelled ids across participants),
  and the ETag, derived from the tag and the bytes;
* (the public participant ids are random, not sequential: :mod:`protocol`.)

The key is not in the database: a copy of the database alone (or of an
export) does not give it, and the experimenter reproduces any plan from the
database (``participants.seq``) and the key with
:func:`study_app.design.plan_participant`.  Losing the key changes nothing
stored; new participants are then planned with the new key.
"""
from __future__ import annotations

import base64
import hashlib
import hmac
import os
import secrets
import threading
from collections import OrderedDict
from pathlib import Path

from caristudy_common.errors import BadInput

KEY_FILE = "blinding.key"
KEY_BYTES = 32
#: characters of an image URL's tag (base64url of the HMAC's first 16 bytes)
TAG_LENGTH = 22
INSTANCE_ENV = "CARISTUDY_INSTANCE"


def default_instance_path() -> Path:
    """Flask's instance folder of the study app (``instance/`` beside the
    package in a source checkout, ``<prefix>/var/study_app.app-instance`` when
    installed), unless ``$CARISTUDY_INSTANCE`` names another."""
    if os.environ.get(INSTANCE_ENV):
        return Path(os.environ[INSTANCE_ENV]).expanduser().resolve()
    from flask import Flask

    return Path(Flask("study_app.app").instance_path)


def load_key(folder=None, *, create: bool = True) -> bytes:
    """The blinding key of the instance folder ``folder`` (default:
    :func:`default_instance_path`), created if missing and ``create``.

    Safe with several processes starting at once: the file is written under a
    temporary name and linked into place, so exactly one key wins."""
    folder = Path(folder) if folder is not None else default_instance_path()
    path = folder / KEY_FILE
    if not path.exists():
        if not create:
            raise BadInput(f"no blinding key at {path}: give the instance folder of the "
                           "server (caristudy serve --instance)")
        try:
            folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            raise BadInput(f"cannot create the instance folder {folder}: {exc.strerror}") from None
        tmp = folder / f".{KEY_FILE}.{os.getpid()}.{secrets.token_hex(4)}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(KEY_BYTES) + "\n")
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass  # another process made it first: use that one
        finally:
            tmp.unlink()
    text = path.read_text().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise BadInput(f"{path} must hold {KEY_BYTES} bytes as {2 * KEY_BYTES} hex digits")
    return key


def keyed_int(key: bytes, *parts) -> int:
    """A 128-bit integer from the key and ``parts`` (HMAC-SHA256): the same
    parts give the same number; without the key it cannot be computed."""
    msg = "\x1f".join(map(str, parts)).encode()
    return int.from_bytes(hmac.new(key, msg, hashlib.sha256).digest()[:16], "big")


def image_tag(key: bytes, slug: str, participant: str, image_id: str) -> str:
    """The URL name of image ``image_id`` for participant ``participant``."""
    msg = f"img\x1f{slug}\x1f{participant}\x1f{image_id}".encode()
    digest = hmac.new(key, msg, hashlib.sha256).digest()[:16]
    return base64.urlsafe_b64encode(digest).decode().rstrip("=")


def image_etag(key: bytes, tag: str, content_digest: str) -> str:
    """The ETag of one participant's URL of an image: changes with the bytes,
    and differs between participants like the URL."""
    msg = f"etag\x1f{tag}\x1f{content_digest}".encode()
    return hmac.new(key, msg, hashlib.sha256).hexdigest()[:32]


class ImageNames:
    """Per participant, tag -> image id of every image the study may show it
    (an LRU of recent participants; building one costs one HMAC per image)."""

    def __init__(self, key: bytes, size: int = 4096):
        self.key = key
        self.size = size
        self.data: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def url_names(self, study, participant: str) -> dict:
        """``{image_id: tag}`` of ``participant`` (what the API's URLs use)."""
        return self._names(study, participant)[1]

    def lookup(self, study, participant: str) -> dict:
        """``{tag: image_id}`` of ``participant`` (what the image route reads)."""
        return self._names(study, participant)[0]

    def _names(self, study, participant: str) -> tuple:
        # a condition with a stimulus folder of its own names its images in a
        # scope of its own (the same image id may be another file there)
        scope = getattr(study, "image_scope", "") or study.slug
        cache_key = (scope, getattr(study, "condition", None), participant)
        with self.lock:
            names = self.data.get(cache_key)
            if names is not None:
                self.data.move_to_end(cache_key)
                return names
        by_id = {image_id: image_tag(self.key, scope, participant, image_id)
                 for image_id in study.stimuli.images if image_id not in study.hidden}
        names = ({tag: image_id for image_id, tag in by_id.items()}, by_id)
        with self.lock:
            self.data[cache_key] = names
            while len(self.data) > self.size:
                self.data.popitem(last=False)
        return names

    def clear(self) -> None:
        with self.lock:
            self.data.clear()


def image_of_url(key: bytes, url: str, image_ids) -> str:
    """The image id behind a participant's image URL
    ``.../s/<slug>/img/<participant>/<tag>`` (the experimenter's side: it
    takes the key); ``image_ids``: the candidates (the stimulus set's)."""
    parts = url.rstrip("/").split("/")
    if len(parts) < 5 or parts[-3] != "img":
        raise ValueError(f"{url!r} is not an image URL /s/<slug>/img/<participant>/<tag>")
    slug, participant, tag = parts[-4], parts[-2], parts[-1]
    for image_id in image_ids:
        if hmac.compare_digest(image_tag(key, slug, participant, image_id), tag):
            return image_id
    raise KeyError(f"no image of {url!r} among the {len(list(image_ids))} candidates")


#: bytes a padding chunk adds at least: PNG (length, type, CRC), JPEG (marker, length)
_PAD_OVERHEAD = {"image/png": 12, "image/jpeg": 4}
_JPEG_SEGMENT_MAX = 65533  # data bytes of one COM segment
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def pad_lengths(images) -> dict:
    """``{mimetype: length}``: every PNG (JPEG) of ``images`` (stimulus-set
    images) is served at the largest one's length plus one padding chunk, so
    that sizes say nothing of the method; other types are served as they are.
    Raises BadInput naming a PNG that does not end with IEND or a JPEG that
    does not start with SOI (no chunk could go in)."""
    sizes: dict = {}
    for img in images:
        if img.mimetype not in _PAD_OVERHEAD:
            continue
        with open(img.path, "rb") as f:
            head = f.read(2)
            f.seek(-min(12, os.path.getsize(img.path)), os.SEEK_END)
            tail = f.read(12)
        if (img.mimetype == "image/png" and tail != _PNG_END) or (
                img.mimetype == "image/jpeg" and head != b"\xff\xd8"):
            raise BadInput(f"{img.path}: not a complete {img.mimetype} file (cannot be padded)")
        sizes.setdefault(img.mimetype, []).append(os.path.getsize(img.path))
    return {t: max(v) + _PAD_OVERHEAD[t] for t, v in sizes.items()}


def padding(mimetype: str, size: int, length: int) -> tuple:
    """``(offset, chunk)``: inserting ``chunk`` at byte ``offset`` of a file of
    ``size`` bytes makes it ``length`` bytes, content viewers ignore: a private
    ancillary PNG chunk ``paDd`` before IEND, or JPEG comment segments after
    SOI (zero bytes)."""
    import struct
    import zlib

    pad = length - size
    if mimetype == "image/png":
        if pad < 12:
            raise ValueError(f"cannot pad a PNG of {size} bytes to {length}")
        body = b"paDd" + b"\x00" * (pad - 12)
        return size - 12, struct.pack(">I", pad - 12) + body + struct.pack(">I", zlib.crc32(body))
    if mimetype == "image/jpeg":
        if pad < 4:
            raise ValueError(f"cannot pad a JPEG of {size} bytes to {length}")
        segments = []
        while pad > 0:
            n = min(pad - 4, _JPEG_SEGMENT_MAX)
            if 0 < pad - (n + 4) < 4:  # leave at least a whole segment for the rest
                n -= 4
            segments.append(b"\xff\xfe" + struct.pack(">H", n + 2) + b"\x00" * n)
            pad -= n + 4
        return 2, b"".join(segments)
    raise ValueError(f"cannot pad {mimetype}")


def pad_image(data: bytes, mimetype: str, length: int) -> bytes:
    """``data`` grown to ``length`` bytes (see :func:`padding`)."""
    if (mimetype == "image/png" and data[-12:] != _PNG_END) or (
            mimetype == "image/jpeg" and data[:2] != b"\xff\xd8"):
        raise ValueError(f"cannot pad: not a complete {mimetype} file")
    offset, chunk = padding(mimetype, len(data), length)
    return data[:offset] + chunk + data[offset:]


def padded_file(path, offset: int, chunk: bytes, block: int = 1 << 16):
    """The bytes of the file at ``path`` with ``chunk`` inserted at ``offset``,
    streamed (the file is opened only once the body is read)."""
    with open(path, "rb") as f:
        left = offset
        while left > 0:
            data = f.read(min(block, left))
            if not data:
                break
            left -= len(data)
            yield data
        yield chunk
        while data := f.read(block):
            yield data
