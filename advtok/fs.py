"""Where bytes live: local paths, ``s3://`` URIs and other fsspec URIs, in one place.

``resolve`` turns what a user wrote into a path object. A local path stays a
``pathlib.Path``, so local code is exactly what it was. A URI becomes an
``ObjectPath``: a (pyarrow filesystem, path) pair with the few ``Path``
methods the readers and writers use (``/``, ``name``, ``parent``,
``read_bytes``, ``write_text``, ``is_dir``, ...). The rest of advtok takes
either and calls the functions here (``walk``, ``copy``, ``open_input``,
``open_output``, ``arrow_file``) where a ``Path`` method would not reach an
object store.

- ``s3://bucket/prefix`` goes through pyarrow's ``S3FileSystem``: credentials
  from the standard AWS variables (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``,
  ``AWS_SESSION_TOKEN``, ``AWS_PROFILE``, ...) and the endpoint from
  ``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL`` (passed on explicitly, so the
  pyarrow version does not matter);
- any other ``scheme://`` goes through fsspec (``gs://`` needs gcsfs,
  ``hf://`` huggingface_hub, ...), wrapped as a pyarrow filesystem; a scheme
  whose package is not installed is one error naming the package;
- ``file://`` and plain paths are local.

An object store cannot rename, so outputs there are written in place with
the file that marks them finished written last (see ``advtok.atomic``).
Every failure of an object store becomes a ``StoreError`` saying what failed
and what to check (credentials, bucket, endpoint).

>>> resolve("/tmp/x")
PosixPath('/tmp/x')
>>> is_local(resolve("~/data"))
True
"""

from __future__ import annotations

import errno
import os
import posixpath
import re
import shutil
import socket
import stat
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from advtok.errors import DatasetError, MissingExtraError, StoreError, first_line

_URI = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$")
COPY_BLOCK = 1 << 24  # bytes per read when a copy has to pass through this process


def _pafs():
    try:
        import pyarrow.fs as pafs
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError("Reading and writing URIs (s3://, gs://, ...) needs the 'pyarrow' package, which is "
                                "not installed. Install it with: pip install 'advtok[lerobot]'") from exc
    return pafs


# -- what a URI scheme opens ----------------------------------------------------------------------

def _s3(rest: str):
    """pyarrow's own S3 client, configured from the standard AWS variables."""
    pafs = _pafs()
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    options = {
        # Opening an output returns at once and a small file is one PutObject at close: fewer round
        # trips, and no multipart upload for the many small files of a dataset.
        "allow_delayed_open": True,
    }
    if endpoint:
        options["endpoint_override"] = endpoint
    bucket = rest.split("/", 1)[0]
    if not region and not endpoint and bucket:
        try:  # as pyarrow's from_uri does: a bucket in another region answers only there
            region = pafs.resolve_s3_region(bucket)
        except OSError:
            region = None  # the first real request then says what is wrong
    if region:
        options["region"] = region
    try:
        return pafs.S3FileSystem(**options)
    except (OSError, ValueError) as exc:
        raise StoreError(f"s3://{rest}: the S3 client could not be set up ({first_line(exc)}); check the AWS "
                         "variables (AWS_ENDPOINT_URL, AWS_REGION, AWS_PROFILE).") from None


def _fsspec(scheme: str, uri: str):
    """Any protocol fsspec knows, where its package is installed, as a pyarrow filesystem."""
    pafs = _pafs()
    try:
        import fsspec.core
        from fsspec.registry import known_implementations
    except ImportError:
        raise StoreError(f"{uri}: {scheme}:// URIs are opened through fsspec, which is not installed; "
                         f"install it with: pip install fsspec (plus the package for {scheme}://).") from None
    try:
        fs, path = fsspec.core.url_to_fs(uri)
    except ImportError:
        known = known_implementations.get(scheme, {})
        package = known.get("class", "").split(".", 1)[0] or f"the fsspec package for {scheme}://"
        raise StoreError(f"{uri}: no filesystem for {scheme}:// is installed; install it with: pip install {package}"
                         ) from None
    except ValueError:
        raise StoreError(f"{uri}: {scheme}:// is not a filesystem advtok or fsspec knows; use a local path, s3:// "
                         "or a URI of an installed fsspec filesystem (gs:// with gcsfs, hf:// with huggingface_hub)."
                         ) from None
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path.rstrip("/")


# Schemes with a filesystem of their own; every other scheme is fsspec's to open.
OPENERS = {"s3": _s3}
LOCAL_SCHEMES = ("file", "local")  # fsspec's names for this machine: plain paths, so overlaps are caught

_OPENED: dict[tuple[str, str], object] = {}  # one client per (scheme, bucket) and process


def resolve(where) -> "Path | ObjectPath":
    """A local ``Path`` (user and symlinks not yet resolved), or an ``ObjectPath`` for a URI.

    >>> str(resolve("file:///tmp/a"))
    '/tmp/a'
    """
    if isinstance(where, ObjectPath):
        return where
    if isinstance(where, os.PathLike):
        return Path(where)
    text = str(where)
    m = _URI.match(text)
    if m is None:
        return Path(text)
    scheme, rest = m.group(1).lower(), m.group(2)
    if scheme in LOCAL_SCHEMES:
        return Path("/" + rest.lstrip("/"))
    opener = OPENERS.get(scheme)
    if opener is None:  # fsspec keeps its own instances
        fs, path = _fsspec(scheme, text)
        return ObjectPath(fs, path, scheme)
    key = (scheme, rest.split("/", 1)[0])
    fs = _OPENED.get(key)
    if fs is None:
        fs = _OPENED[key] = opener(rest)
    return ObjectPath(fs, rest.strip("/"), scheme)


def is_local(path) -> bool:
    """True for a path on this machine's filesystems (links and renames work there)."""
    return not isinstance(resolve(path), ObjectPath)


# -- errors ---------------------------------------------------------------------------------------

# What an object store's error text means, and what to do about it (first match wins).
ADVICE = (
    (("ACCESS_DENIED", "AccessDenied", "INVALID_ACCESS_KEY_ID", "InvalidAccessKeyId", "SIGNATURE_DOES_NOT_MATCH",
      "SignatureDoesNotMatch", "403", "Forbidden", "EXPIRED_TOKEN"),
     "access denied; check the credentials (AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or AWS_PROFILE) and that "
     "they may read (for an input) or write (for an output) there"),
    (("NO_SUCH_BUCKET", "NoSuchBucket"),
     "the bucket does not exist; check the URI (and AWS_ENDPOINT_URL or the region), or create the bucket"),
    (("NETWORK_CONNECTION", "Could not connect", "curlCode", "Couldn't resolve host", "Connection refused"),
     "the object store could not be reached; check AWS_ENDPOINT_URL (or the region) and the network"),
)


def store_error(where, exc: BaseException, doing: str) -> StoreError:
    """A ``StoreError`` for what an object store said while ``doing`` something with ``where``."""
    text = str(exc)
    for needles, advice in ADVICE:
        if any(n in text for n in needles):
            return StoreError(f"{where}: {advice} (while {doing}: {first_line(exc)}).")
    return StoreError(f"{where}: {doing} failed ({first_line(exc)}); check the URI, the credentials and the "
                      "endpoint.")


@contextmanager
def _store_call(where, doing: str, missing: str = "error"):
    """Turns an ``OSError`` of the object store into ``store_error(where, exc, doing)``.

    ``missing`` says what a missing object is instead: ``"raise"``, a ``FileNotFoundError`` naming
    ``where`` (after checking its bucket, so a wrong bucket is named as such), or ``"ignore"``.
    """
    try:
        yield
    except FileNotFoundError as exc:
        if missing == "ignore":
            return
        if missing == "raise":
            where._check_bucket()
            raise FileNotFoundError(2, "no such object", str(where)) from None
        raise store_error(where, exc, doing) from None
    except OSError as exc:
        raise store_error(where, exc, doing) from None


# -- paths in an object store ---------------------------------------------------------------------

@dataclass(frozen=True)
class ObjectPath:
    """A path in a pyarrow filesystem (an object store, or an fsspec filesystem), with a ``Path``-like surface.

    Folders are implicit: a prefix is a folder when objects lie under it, and
    ``mkdir`` has nothing to do.
    """

    fs: object = field(compare=False, repr=False)  # pyarrow.fs.FileSystem
    path: str  # inside ``fs``: "bucket/key" (no leading or trailing slash for S3)
    scheme: str

    def __str__(self) -> str:
        return f"{self.scheme}://{self.path}"  # an absolute path (memory://, local fsspec) keeps its slash

    def __repr__(self) -> str:
        return f"ObjectPath({str(self)!r})"

    def __lt__(self, other: "ObjectPath") -> bool:
        # Part by part, as pathlib sorts: a listing then comes in the order a local walk of the same files has
        # (a string sort puts "a-b/x" before "a/x"), so files, episodes and fit samples keep one order.
        return (self.scheme, self.path.split("/")) < (other.scheme, other.path.split("/"))

    def __truediv__(self, rel) -> "ObjectPath":
        joined = posixpath.normpath(posixpath.join(self.path, str(rel)))
        return ObjectPath(self.fs, joined, self.scheme)

    @property
    def name(self) -> str:
        return posixpath.basename(self.path)

    @property
    def parent(self) -> "ObjectPath":
        return ObjectPath(self.fs, posixpath.dirname(self.path), self.scheme)

    @property
    def parents(self) -> tuple["ObjectPath", ...]:
        out, p = [], self
        while "/" in p.path.strip("/"):
            p = p.parent
            out.append(p)
        return tuple(out)

    @property
    def bucket(self) -> "ObjectPath":
        """The first part of the path: the bucket (or container) that everything below lives in."""
        lead = "/" if self.path.startswith("/") else ""
        return ObjectPath(self.fs, lead + self.path.lstrip("/").split("/", 1)[0], self.scheme)

    def relative_to(self, other: "ObjectPath") -> PurePosixPath:
        base = other.path.rstrip("/") + "/"
        if not self.path.startswith(base):
            raise ValueError(f"{self} is not inside {other}")
        return PurePosixPath(self.path[len(base):])

    def expanduser(self) -> "ObjectPath":
        return self

    def resolve(self) -> "ObjectPath":
        return self

    # -- metadata
    def _info(self):
        with _store_call(self, "looking it up"):
            info = self.fs.get_file_info(self.path)
        if info.type == _pafs().FileType.NotFound:
            self._check_bucket()
        return info

    def _check_bucket(self) -> None:
        """A missing bucket is an error, not an empty folder: nothing can be read from it or written to it."""
        bucket = self.bucket
        if (self.scheme, bucket.path) in _BUCKETS_SEEN:
            return
        with _store_call(bucket, "looking up the bucket"):
            found = self.fs.get_file_info(bucket.path).type != _pafs().FileType.NotFound
        if not found:
            raise StoreError(f"{self}: the bucket {bucket} does not exist (or these credentials cannot see it); "
                             "check the URI, AWS_ENDPOINT_URL or the region, or create the bucket.")
        _BUCKETS_SEEN.add((self.scheme, bucket.path))

    def exists(self) -> bool:
        return self._info().type != _pafs().FileType.NotFound

    def is_dir(self) -> bool:
        return self._info().type == _pafs().FileType.Directory

    def is_file(self) -> bool:
        return self._info().type == _pafs().FileType.File

    def is_symlink(self) -> bool:
        return False

    def iterdir(self):
        """The files and folders directly under this folder, sorted."""
        pafs = _pafs()
        with _store_call(self, "listing"):
            infos = self.fs.get_file_info(pafs.FileSelector(self.path, allow_not_found=True))
        return iter(sorted(ObjectPath(self.fs, i.path, self.scheme) for i in infos))

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing to do: a prefix exists once an object lies under it."""

    # -- bytes
    def read_bytes(self) -> bytes:
        with _store_call(self, "reading", missing="raise"), self.fs.open_input_stream(self.path) as fh:
            return fh.read()

    def read_text(self, encoding: str = "utf-8", errors: str = "strict") -> str:
        return self.read_bytes().decode(encoding, errors)

    def write_bytes(self, data: bytes) -> int:
        with _store_call(self, "writing"), self.fs.open_output_stream(self.path) as fh:
            fh.write(data)
        return len(data)

    def write_text(self, text: str, encoding: str = "utf-8") -> int:
        return self.write_bytes(text.encode(encoding))

    def unlink(self, missing_ok: bool = False) -> None:
        with _store_call(self, "deleting", missing="ignore" if missing_ok else "raise"):
            self.fs.delete_file(self.path)


_BUCKETS_SEEN: set[tuple[str, str]] = set()  # buckets found to exist, by scheme


# -- operations on either kind of path ------------------------------------------------------------

def arrow_file(path):
    """What pyarrow's readers take for ``path``: the local path itself, or an open file of the store."""
    if not isinstance(path, ObjectPath):
        return os.fspath(path)
    with _store_call(path, "opening", missing="raise"):
        return path.fs.open_input_file(path.path)


def open_input(path):
    """A binary file to read (seekable): ``open(path, "rb")`` locally."""
    path = resolve(path)
    return arrow_file(path) if isinstance(path, ObjectPath) else open(path, "rb")


def open_output(path):
    """A binary file to write, replacing what was there: ``open(path, "wb")`` locally."""
    path = resolve(path)
    if not isinstance(path, ObjectPath):
        return open(path, "wb")
    with _store_call(path, "writing"):
        return path.fs.open_output_stream(path.path)


def walk(folder, links: list | None = None) -> list:
    """Every file under ``folder``, sorted; locally with symlinks followed (``_local_walk``).

    An object store has no links: a listing of every object under the prefix.
    """
    if not isinstance(folder, ObjectPath):
        return _local_walk(Path(folder), links)
    pafs = _pafs()
    with _store_call(folder, "listing"):
        infos = folder.fs.get_file_info(pafs.FileSelector(folder.path, recursive=True, allow_not_found=True))
    return sorted(ObjectPath(folder.fs, i.path, folder.scheme) for i in infos if i.type == pafs.FileType.File)


def _local_walk(folder: Path, links: list | None = None) -> list[Path]:
    """Every file under ``folder``, sorted, with symlinked folders and files followed.

    Paths keep the names under ``folder`` (a link's own path, not its
    target's). A dangling link, a cycle of links or a folder that cannot be
    listed is a ``DatasetError`` naming it: a file skipped here would be a file
    silently missing from every output. ``links`` collects the real paths the
    symlinks lead to.
    """
    found: list[Path] = []

    def visit(where: Path, ancestors: frozenset) -> None:
        try:
            entries = sorted(os.scandir(where), key=lambda e: e.name)
        except OSError as exc:
            raise DatasetError(f"{where}: cannot be listed ({exc.strerror or exc}); make it readable.") from None
        for entry in entries:
            path = Path(entry.path)
            try:
                st = os.stat(path)  # follows symlinks
            except OSError as exc:
                if not entry.is_symlink():
                    raise DatasetError(f"{path}: cannot be read ({exc.strerror or exc}); make it readable.") from None
                target = os.readlink(path)
                if exc.errno == errno.ELOOP:
                    raise DatasetError(f"{path}: a cycle of symlinks (it leads to {target}); remove the link.") from None
                raise DatasetError(
                    f"{path}: a symlink to {target}, which {'does not exist' if exc.errno == errno.ENOENT else 'cannot be read'}; "
                    "restore its target or remove the link."
                ) from None
            if entry.is_symlink() and links is not None:
                links.append(Path(os.path.realpath(path)))
            if stat.S_ISDIR(st.st_mode):
                key = (st.st_dev, st.st_ino)
                if key in ancestors:
                    raise DatasetError(
                        f"{path}: a symlink cycle: it leads back to {os.path.realpath(path)}, a folder that holds it; "
                        "remove the link."
                    )
                visit(path, ancestors | {key})
            elif stat.S_ISREG(st.st_mode):
                found.append(path)

    top = os.stat(folder)
    visit(Path(folder), frozenset({(top.st_dev, top.st_ino)}))
    return sorted(found)


def copy(src, dst) -> None:
    """Copy the file ``src`` to ``dst`` (whose folder exists): by the kernel locally, by the server within one
    object store, else streamed through this process."""
    if not isinstance(src, ObjectPath) and not isinstance(dst, ObjectPath):
        shutil.copyfile(src, dst)
        return
    if isinstance(src, ObjectPath) and isinstance(dst, ObjectPath) and src.fs is dst.fs:
        with _store_call(src, f"copying to {dst}"):
            src.fs.copy_file(src.path, dst.path)  # S3: CopyObject, the bytes never leave the store
        return
    with open_input(src) as fin, open_output(dst) as fout:
        shutil.copyfileobj(fin, fout, COPY_BLOCK)


def copy_tree(src, dst) -> None:
    """Copy every file under the folder ``src`` to the same place under ``dst`` (which does not exist locally)."""
    if not isinstance(src, ObjectPath) and not isinstance(dst, ObjectPath):
        shutil.copytree(src, dst)
        return
    for f in walk(src):
        target = dst / f.relative_to(src).as_posix()
        target.parent.mkdir(parents=True, exist_ok=True)
        copy(f, target)


def remove_tree(folder) -> None:
    """Delete ``folder`` and everything under it (an object store: every object under the prefix)."""
    if not isinstance(folder, ObjectPath):
        shutil.rmtree(folder, ignore_errors=True)
        return
    # One call for the whole prefix; deleting the objects one by one would leave the emptied folder's own
    # marker object, which pyarrow's S3 client writes so that a folder outlives its last file.
    with _store_call(folder, "deleting", missing="ignore"):
        folder.fs.delete_dir(folder.path)


@contextmanager
def local_folder(folder):
    """A local folder with the files of ``folder``: itself, or a temporary download of an object store's
    (small folders only: a tokenizer artifact). The download is removed afterwards."""
    if not isinstance(folder, ObjectPath):
        yield Path(folder)
        return
    tmp = Path(tempfile.mkdtemp(prefix="advtok-fetch-"))
    try:
        copy_tree(folder, tmp)
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def arrow_output(path) -> tuple[str, object]:
    """(where, filesystem) for pyarrow's writers: the local path and None, or the store's path and filesystem."""
    if not isinstance(path, ObjectPath):
        return os.fspath(path), None
    return path.path, path.fs


def writer_id() -> dict:
    """Who is writing: recorded in an unfinished output so a later run can tell a live writer from a dead one."""
    return {"host": socket.gethostname(), "pid": os.getpid()}
