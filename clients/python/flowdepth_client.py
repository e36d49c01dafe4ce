"""A small Python client for flowdepth's gRPC and REST APIs.

The gRPC stubs are generated from proto/flowdepth/v1/flowdepth.proto by scripts/setup
(grpcio-tools) into clients/python/gen/; they are not committed. Run
`python -m grpc_tools.protoc -I proto --python_out=clients/python/gen
--grpc_python_out=clients/python/gen proto/flowdepth/v1/flowdepth.proto` to make them by hand.

    from flowdepth_client import Frame, GrpcClient, RestClient
    frames = [Frame(name, jpeg_bytes, (fx, fy, cx, cy), c2w_4x4), ...]
    depth, confidence = GrpcClient("127.0.0.1:8080").estimate(frames, targets=[1])[0][:2]
    depth, confidence = RestClient("http://127.0.0.1:8080").estimate(frames, targets=[1])[0][:2]
"""

import base64
import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "gen"))

import grpc  # noqa: E402
import requests  # noqa: E402

from flowdepth.v1 import flowdepth_pb2 as pb  # noqa: E402
from flowdepth.v1 import flowdepth_pb2_grpc as pb_grpc  # noqa: E402


@dataclasses.dataclass
class Frame:
    """One frame: PNG/JPEG bytes, intrinsics (fx, fy, cx, cy), 4x4 camera-to-world pose."""

    name: str
    image: bytes
    intrinsics: tuple
    c2w: np.ndarray


class ApiError(Exception):
    """An error answer: `code` is the HTTP status or the gRPC code name."""

    def __init__(self, code, message):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def _map(m):
    """A response DenseMap (float32 encoding) as a (height, width) float32 array."""
    return np.frombuffer(m.data, dtype="<f4").reshape(m.height, m.width)


class GrpcClient:
    def __init__(self, target, token=None, max_message_bytes=256 << 20):
        options = [("grpc.max_receive_message_length", max_message_bytes), ("grpc.max_send_message_length", max_message_bytes)]
        self.channel = grpc.insecure_channel(target, options=options)
        self.stub = pb_grpc.DepthServiceStub(self.channel)
        self.metadata = [("authorization", f"Bearer {token}")] if token else []

    @staticmethod
    def frame(f):
        fx, fy, cx, cy = f.intrinsics
        return pb.Frame(
            name=f.name,
            image=pb.Image(encoded=f.image),
            intrinsics=pb.Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy),
            pose=pb.Pose(matrix=[float(v) for v in np.asarray(f.c2w).reshape(16)], convention=pb.POSE_CONVENTION_CAMERA_TO_WORLD),
        )

    @staticmethod
    def options(scene="indoor", refine=True, fusion="classical", preset="fast"):
        return pb.Options(
            scene=pb.SCENE_PRESET_INDOOR if scene == "indoor" else pb.SCENE_PRESET_OUTDOOR,
            refine=refine,
            fusion={"none": pb.FUSION_MODE_NONE, "classical": pb.FUSION_MODE_CLASSICAL, "onnx": pb.FUSION_MODE_ONNX}[fusion],
            flow_preset={"fast": pb.FLOW_PRESET_FAST, "medium": pb.FLOW_PRESET_MEDIUM, "accurate": pb.FLOW_PRESET_ACCURATE}[preset],
        )

    def estimate(self, frames, targets=(), timeout=120, **options):
        """[(name, depth, confidence, sources)] per target."""
        request = pb.EstimateRequest(frames=[self.frame(f) for f in frames], targets=list(targets), options=self.options(**options))
        try:
            reply = self.stub.Estimate(request, timeout=timeout, metadata=self.metadata)
        except grpc.RpcError as e:
            raise ApiError(e.code().name, e.details()) from None
        return [(r.name, _map(r.depth), _map(r.confidence), [s.name for s in r.sources]) for r in reply.results]

    def track(self, frames, timeout=300, **options):
        """Streams frames; yields (sequence, name, depth or None, skip message or None)."""

        def requests_():
            for i, f in enumerate(frames):
                yield pb.TrackRequest(frame=self.frame(f), options=self.options(**options) if i == 0 else None)

        for r in self.stub.Track(requests_(), timeout=timeout, metadata=self.metadata):
            if r.HasField("result"):
                yield r.sequence, r.name, _map(r.result.depth), None
            else:
                yield r.sequence, r.name, None, r.skip.message

    def info(self):
        return self.stub.Info(pb.InfoRequest(), metadata=self.metadata)


class RestClient:
    def __init__(self, url, token=None):
        self.url = url.rstrip("/")
        self.session = requests.Session()
        if token:
            self.session.headers["Authorization"] = f"Bearer {token}"

    @staticmethod
    def frame(f, part=None):
        fx, fy, cx, cy = f.intrinsics
        image = {"part": part} if part else {"data": base64.b64encode(f.image).decode()}
        return {"name": f.name, "image": image, "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy}, "c2w": np.asarray(f.c2w).tolist()}

    def _answer(self, r):
        if r.status_code != 200:
            error = r.json()["error"]
            raise ApiError(r.status_code, error["message"])
        out = []
        body = r.json()
        for m in body["maps"]:
            d, c = (np.frombuffer(base64.b64decode(m[k]["data"]), dtype="<f4").reshape(m[k]["height"], m[k]["width"]) for k in ("depth", "confidence"))
            summary = next(t for t in body["summary"]["targets"] if t["index"] == m["index"])
            out.append((m["name"], d, c, [s["name"] for s in summary["sources"]]))
        return out

    @staticmethod
    def body(frames, targets, scene="indoor", refine=True, fusion="classical", preset="fast", parts=False):
        return {
            "frames": [RestClient.frame(f, f"img{i}" if parts else None) for i, f in enumerate(frames)],
            "targets": list(targets) or None,
            "options": {"scene": scene, "refine": refine, "fusion": fusion},
            "flow": {"preset": preset},
        }

    def estimate(self, frames, targets=(), timeout=120, **options):
        """JSON with base64 images: [(name, depth, confidence, sources)] per target."""
        return self._answer(self.session.post(f"{self.url}/v1/estimate", json=self.body(frames, targets, **options), timeout=timeout))

    def estimate_multipart(self, frames, targets=(), timeout=120, **options):
        """multipart/form-data: the JSON part `request` and one binary part per image."""
        import json

        files = [("request", (None, json.dumps(self.body(frames, targets, parts=True, **options)), "application/json"))]
        files += [(f"img{i}", (f"{f.name}.jpg", f.image, "image/jpeg")) for i, f in enumerate(frames)]
        return self._answer(self.session.post(f"{self.url}/v1/estimate", files=files, timeout=timeout))

    def depth_png16(self, frames, target, timeout=120, **options):
        """The bare 16-bit PNG of one target's depth (value / 256 = metres)."""
        r = self.session.post(f"{self.url}/v1/estimate", params={"target": target, "format": "png16"}, json=self.body(frames, [], **options), timeout=timeout)
        if r.status_code != 200:
            raise ApiError(r.status_code, r.json()["error"]["message"])
        return r.content

    def info(self):
        return self.session.get(f"{self.url}/v1/info", timeout=10).json()
