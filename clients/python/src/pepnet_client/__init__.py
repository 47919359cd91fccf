"""pepnet client SDK: cut an event stream into windows on the device, get camera poses from a pepnet server.

    from pepnet_client import PoseClient, Windower

    windower = Windower(n=1024)  # the server's N (PoseClient.model_info().num_points)
    with PoseClient("http://127.0.0.1:8000", grpc_target="127.0.0.1:50051") as client:
        for t, x, y, p in camera_chunks():
            for pose in client.predict(windower.push(t, x, y, p)):
                print(pose.seq, pose.translation, pose.quaternion)

See docs/CLIENTS.md.
"""

from pepnet_client.aio import AsyncPoseClient
from pepnet_client.client import PoseClient
from pepnet_client.filter import PoseFilter
from pepnet_client.local import LocalPoseModel  # onnxruntime is imported when a model is loaded
from pepnet_client.pose import Pose, PoseError
from pepnet_client.session import Backoff, StreamSession, StreamStats
from pepnet_client.windower import Window, Windower

__all__ = [
    "AsyncPoseClient",
    "Backoff",
    "LocalPoseModel",
    "Pose",
    "PoseClient",
    "PoseError",
    "PoseFilter",
    "StreamSession",
    "StreamStats",
    "Window",
    "Windower",
]
__version__ = "0.1.0"
