#include "pepnet_client/client.hpp"

#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <chrono>
#include <cstring>
#include <thread>

#include "wire.hpp"

namespace pepnet {

namespace {

using Clock = std::chrono::system_clock;

// The array's bytes, little-endian as the wire wants them (a plain copy on little-endian hosts).
template <class V>
std::string le_bytes(const std::vector<V>& v) {
  std::string out(v.size() * sizeof(V), '\0');
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
  if (!v.empty()) std::memcpy(out.data(), v.data(), out.size());
#else
  for (std::size_t i = 0; i < v.size(); ++i)
    for (std::size_t b = 0; b < sizeof(V); ++b)
      out[i * sizeof(V) + b] = static_cast<char>(static_cast<uint64_t>(v[i]) >> (8 * b));
#endif
  return out;
}

std::shared_ptr<grpc::ChannelCredentials> or_insecure(std::shared_ptr<grpc::ChannelCredentials> c) {
  return c ? c : grpc::InsecureChannelCredentials();
}

}  // namespace

v1::EventWindow encode(const Window& w) {
  v1::EventWindow m;
  m.set_num_events(static_cast<uint32_t>(w.size()));
  m.set_t(le_bytes(w.t));
  m.set_x(le_bytes(w.x));
  m.set_y(le_bytes(w.y));
  m.set_p(le_bytes(w.p));
  m.set_seq(w.seq);
  return m;
}

PoseClient::PoseClient(std::string target, ClientOptions options)
    : target_(std::move(target)), options_(std::move(options)), rng_(std::random_device{}()) {
  if (options_.retries < 0) {
    throw std::invalid_argument("retries: must be >= 0, got " + std::to_string(options_.retries));
  }
  channel_ = grpc::CreateChannel(target_, or_insecure(options_.credentials));
  stub_ = v1::PoseService::NewStub(channel_);
}

// call(context) again after a busy or not-ready answer while retries and time remain: after the
// server's retry-after hint, or a jittered exponential backoff, within the call's deadline.
template <class Reply, class Call>
Reply PoseClient::retrying(Call call) {
  // system_clock: what grpc::ClientContext::set_deadline takes
  const auto deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                           std::chrono::duration<double>(options_.timeout_s));
  for (int attempt = 0;; ++attempt) {
    grpc::ClientContext context;
    context.set_deadline(std::max(deadline, Clock::now() + std::chrono::milliseconds(1)));
    context.set_wait_for_ready(options_.wait_for_ready);
    if (!options_.token.empty()) context.AddMetadata("authorization", "Bearer " + options_.token);
    Reply reply;
    const grpc::Status status = call(&context, &reply);
    if (status.ok()) return reply;
    PoseError err = wire::from_status(status, context);
    if (!wire::busy(err) || attempt >= options_.retries) throw err;
    const double backoff =
        std::min(2.0, 0.05 * (1 << attempt)) * std::uniform_real_distribution<double>(0.8, 1.2)(rng_);
    const double hint = err.retry_after_s.value_or(0.0) * std::uniform_real_distribution<double>(1.0, 1.2)(rng_);
    const auto pause = std::chrono::duration<double>(std::max(backoff, hint));
    if (Clock::now() + pause >= deadline) throw err;
    std::this_thread::sleep_for(pause);
  }
}

std::vector<Pose> PoseClient::predict(const std::vector<Window>& windows) {
  if (windows.empty()) return {};  // a push that completed no window
  v1::PredictRequest request;
  for (const Window& w : windows) *request.add_windows() = encode(w);
  const auto reply = retrying<v1::PredictResponse>([&](grpc::ClientContext* c, v1::PredictResponse* r) {
    return stub_->Predict(c, request, r);
  });
  std::vector<Pose> poses;
  for (const v1::Pose& p : reply.poses()) poses.push_back(wire::from_message(p));
  return poses;
}

v1::ModelInfo PoseClient::model_info() {
  return retrying<v1::ModelInfo>([&](grpc::ClientContext* c, v1::ModelInfo* r) {
    return stub_->GetModelInfo(c, v1::GetModelInfoRequest(), r);
  });
}

StreamSession PoseClient::stream(WindowSource windows, StreamOptions options) {
  Connection connection;
  connection.targets.push_back(target_);
  for (const std::string& t : options.fallback_targets) connection.targets.push_back(t);
  if (!options_.token.empty()) connection.metadata.emplace_back("authorization", "Bearer " + options_.token);
  connection.credentials = options_.credentials;
  if (options.window_timeout_s < 0) options.window_timeout_s = options_.timeout_s;
  return StreamSession(std::move(windows), std::move(connection), std::move(options));
}

}  // namespace pepnet
