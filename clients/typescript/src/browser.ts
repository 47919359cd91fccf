// The SDK's parts that run in a browser, bundled by scripts/viewer.cjs into server/static/vendor for
// the viewer page: the windower, the local model (with onnxruntime-web passed as `ort`), the pose
// filter and the events.txt parser. Everything else here needs Node (gRPC, files).
export { Windower, makeWindow, timestampUs } from "./windower";
export type { Events, Window } from "./windower";
export { LocalPoseModel, pepnetMetadata } from "./local";
export type { Pose } from "./pose";
export { PoseFilter } from "./filter";
export { micros, parseEvents } from "./eventtext";
export type { EventChunk } from "./eventtext";
