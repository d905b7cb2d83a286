"""A client for the job API (gRPC `metahrl.v1.Coordinator`), over the stubs generated from
the project's protos and shipped in the wheel (`metahrl.v1.coordinator_pb2[_grpc]`).

    c = metahrl.Client("127.0.0.1:50051", token="...")
    job = c.submit("quick")                      # a job preset's name, or a spec dict / JSON file
    for p in c.watch(job["job_id"]):             # progress until the job ends
        print(p["stage"], p.get("unit"), p.get("iteration"))
    print(c.results(job["job_id"])["table1"])

Messages come back as dicts in the proto's JSON form (field names as in the .proto, every
field present). Errors: InvalidArgument (a bad spec, naming the field) raises ValueError,
NotFound KeyError, Unauthenticated and PermissionDenied PermissionError, and any other status
`metahrl.client.JobApiError`, each with the server's message.
"""

import json
import os

import grpc
from google.protobuf import json_format

from .v1 import coordinator_pb2 as pb
from .v1 import coordinator_pb2_grpc as pb_grpc


class JobApiError(RuntimeError):
    """A job API call failed with a status other than the ones mapped to builtin errors."""

    def __init__(self, code, message):
        super().__init__(f"{code.name}: {message}")
        self.code = code


_ERRORS = {
    grpc.StatusCode.INVALID_ARGUMENT: ValueError,
    grpc.StatusCode.NOT_FOUND: KeyError,
    grpc.StatusCode.UNAUTHENTICATED: PermissionError,
    grpc.StatusCode.PERMISSION_DENIED: PermissionError,
}


def _raise(err):
    code, details = err.code(), err.details()
    raise _ERRORS.get(code, lambda m: JobApiError(code, m))(details) from None


def _dict(msg):
    return json_format.MessageToDict(msg, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)


class Client:
    """`url`: host:port, optionally with http:// (plain) or https:// (TLS with the system's
    roots). `token`: the server's bearer token (None for a server run with --no-auth)."""

    def __init__(self, url, token=None, timeout=30.0):
        target, tls = url, False
        if url.startswith("https://"):
            target, tls = url[len("https://"):], True
        elif url.startswith("http://"):
            target = url[len("http://"):]
        target = target.rstrip("/")
        self._channel = grpc.secure_channel(target, grpc.ssl_channel_credentials()) if tls \
            else grpc.insecure_channel(target)
        self._stub = pb_grpc.CoordinatorStub(self._channel)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self._timeout = timeout

    def close(self):
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method, request, timeout=None):
        try:
            return method(request, metadata=self._metadata, timeout=timeout or self._timeout)
        except grpc.RpcError as err:
            _raise(err)

    def submit(self, job):
        """Submits a job: a built-in preset's name ("quick", "paper"), a spec dict (the JSON
        form of JobSpec, as in the job files), a dict {"spec": {...}} or {"preset": ...} as the
        job files are, or the path of such a JSON file. Returns the stored job."""
        if isinstance(job, (str, os.PathLike)) and os.path.isfile(job):
            with open(job) as f:
                job = json.load(f)
        if isinstance(job, str):
            request = pb.SubmitJobRequest(preset=job)
        elif isinstance(job, dict):
            body = job if ("spec" in job or "preset" in job) else {"spec": job}
            request = pb.SubmitJobRequest()
            try:
                json_format.ParseDict(body, request)
            except json_format.ParseError as err:
                raise ValueError(f"job: {err}") from None
        else:
            raise ValueError(f"job: expected a preset name, a spec dict or a JSON file, got {type(job).__name__}")
        return _dict(self._call(self._stub.SubmitJob, request))

    def get(self, job_id):
        return _dict(self._call(self._stub.GetJob, pb.GetJobRequest(job_id=job_id)))

    def watch(self, job_id):
        """Progress messages (dicts) until the job ends: one at once, then one per recorded
        step. The iterator ends when the server closes the stream (the job is over)."""
        try:
            for p in self._stub.WatchJob(pb.WatchJobRequest(job_id=job_id), metadata=self._metadata):
                yield _dict(p)
        except grpc.RpcError as err:
            _raise(err)

    def results(self, job_id):
        """Table 1, Figure 2 and Table 2 as data (partial while the job runs)."""
        return _dict(self._call(self._stub.GetResults, pb.GetResultsRequest(job_id=job_id)))

    def list(self, page_size=0):
        """Every job, oldest first (all pages)."""
        jobs, token = [], ""
        while True:
            page = self._call(self._stub.ListJobs, pb.ListJobsRequest(page_size=page_size, page_token=token))
            jobs.extend(_dict(j) for j in page.jobs)
            token = page.next_page_token
            if not token:
                return jobs

    def cancel(self, job_id):
        return _dict(self._call(self._stub.CancelJob, pb.CancelJobRequest(job_id=job_id)))
