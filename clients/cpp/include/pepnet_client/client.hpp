// PoseClient: windows to the pepnet server's gRPC door (proto/pepnet/v1/pose_service.proto):
// Predict, GetModelInfo, and StreamPoses as a resumable StreamSession.
#pragma once

#include <memory>
#include <random>
#include <string>
#include <vector>

#include "pepnet/v1/pose_service.grpc.pb.h"
#include "pepnet_client/pose.hpp"
#include "pepnet_client/session.hpp"
#include "pepnet_client/windower.hpp"


namespace pepnet {

struct ClientOptions {
  double timeout_s = 10.0;  // each call's deadline, retries included; in a stream, each window's
  std::string token;        // the server's bearer token, if it requires one
  std::shared_ptr<grpc::ChannelCredentials> credentials;  // TLS (grpc::SslCredentials); null: insecure
  int retries = 2;  // tries again after RESOURCE_EXHAUSTED / UNAVAILABLE (busy, not ready, unreachable)
  bool wait_for_ready = false;  // calls wait for the channel to connect (within their deadline)
};

// The wire's EventWindow: the arrays as little-endian bytes.
v1::EventWindow encode(const Window& w);

class PoseClient {
 public:
  explicit PoseClient(std::string target, ClientOptions options = {});

  // One pose per window, in order (an empty list: no call).
  std::vector<Pose> predict(const std::vector<Window>& windows);
  // The served model and the server's limits (num_points is N, sensor size, min/max events, ...).
  v1::ModelInfo model_info();
  // StreamPoses as a resumable session (session.hpp): one answer per window, exactly once, in order.
  StreamSession stream(WindowSource windows, StreamOptions options = {});

 private:
  template <class Reply, class Call>
  Reply retrying(Call call);

  std::string target_;
  ClientOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::PoseService::Stub> stub_;
  std::mt19937_64 rng_;
};

}  // namespace pepnet
