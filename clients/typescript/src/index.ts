// @pepnet/client: cut an event stream into windows on the device, get camera poses from a
// pepnet server. See docs/CLIENTS.md.
export { Windower, makeWindow, relativePoints, sampleIndices, timestampUs } from "./windower";
export type { Events, Window } from "./windower";
export { encodeWindow } from "./encode";
export type { EncodedWindow } from "./encode";
export { PoseClient } from "./client";
export type { InferredPose, ModelInfo, PoseClientOptions, Transport } from "./client";
export { PoseError } from "./pose";
export type { Pose } from "./pose";
export { StreamSession, retryable } from "./session";
export type { Answer, Backoff, Policy, StreamOptions, StreamStats } from "./session";
export { LocalPoseModel, pepnetMetadata } from "./local";
export type { LocalOptions } from "./local";
export { FILTER_DEFAULTS, PoseFilter, eulerXyz } from "./filter";
export type { PoseFilterOptions, Quat, Vec3 } from "./filter";
export { micros, readEvents, tumLine } from "./files";
export { parseEvents } from "./eventtext";
export type { EventChunk } from "./files";
