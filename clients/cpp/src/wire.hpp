// What the client and the session share: the wire's messages and statuses as the SDK's types, and
// the retry rules (the same as the Python SDK's pose.py, session.py and client.py).
#pragma once

#include <grpcpp/grpcpp.h>

#include <optional>
#include <random>
#include <string>

#include "pepnet/v1/pose_service.pb.h"
#include "pepnet_client/pose.hpp"
#include "pepnet_client/session.hpp"

namespace pepnet::wire {

Pose from_message(const v1::Pose& m);
// A failed call: the status details, and the field and reason from the trailing metadata.
PoseError from_status(const grpc::Status& status, const grpc::ClientContext& context);
// One window of a stream refused (the stream goes on).
PoseError from_window_error(const v1::WindowError& e);
// grpc::StatusCode's name in lower case ("resource_exhausted"): the reason when the server gave none.
std::string code_name(int code);
// Worth sending again (to this server later, or to another): busy, going away or gone; never a
// window or request that breaks a rule.
bool retryable(const PoseError& err);
// A busy refusal of a unary call (the server's reasons it answers with Retry-After, server/core.py).
bool busy(const PoseError& err);
double delay_s(const Backoff& backoff, int failures, std::mt19937_64& rng);

}  // namespace pepnet::wire
