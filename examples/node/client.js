// Ask a running GACGN server for grasps on a box, for two grippers, and check the best pose for collision.
//
//   make serve                      # in another shell (or docker run -p 50051:50051 gacgn-server)
//   cd examples/node && npm ci && node client.js
//
// GACGN_TARGET overrides the address (default localhost:50051). A server on TLS: GACGN_TLS_CA (the CA's PEM file;
// with GACGN_TLS_CERT and GACGN_TLS_KEY for mutual TLS); one started with --auth-token-file: GACGN_TOKEN (sent as
// `authorization: Bearer ...` metadata). Frames and units: world frame, metres;
// poses are 4x4 row-major T_world_child (see proto/gacgn/v1/grasp_planner.proto).
"use strict";

const fs = require("fs");
const path = require("path");
const grpc = require("@grpc/grpc-js");
const protoLoader = require("@grpc/proto-loader");

const PROTO_ROOT = path.join(__dirname, "..", "..", "proto");
const definition = protoLoader.loadSync("gacgn/v1/grasp_planner.proto", {
  includeDirs: [PROTO_ROOT],
  keepCase: true,
  longs: Number,
  enums: String,
  defaults: true,
  oneofs: true,
});
const gacgn = grpc.loadPackageDefinition(definition).gacgn.v1;

// --- Tensors: raw little-endian bytes with a dtype and a shape ---------------------------------
function float32Tensor(rows, columns) {
  const data = Buffer.alloc(rows.length * columns * 4);
  rows.forEach((row, i) => row.forEach((v, j) => data.writeFloatLE(v, 4 * (i * columns + j))));
  return { dtype: "DATA_TYPE_FLOAT32", shape: [rows.length, columns], data };
}

function boolTensor(values) {
  return { dtype: "DATA_TYPE_BOOL", shape: [values.length], data: Buffer.from(values.map((v) => (v ? 1 : 0))) };
}

function float64PosesTensor(matrices) {
  const data = Buffer.alloc(matrices.length * 16 * 8);
  matrices.forEach((m, k) => m.forEach((v, i) => data.writeDoubleLE(v, 8 * (16 * k + i))));
  return { dtype: "DATA_TYPE_FLOAT64", shape: [matrices.length, 4, 4], data };
}

function float64Tensor(values) {
  const data = Buffer.alloc(values.length * 8);
  values.forEach((v, i) => data.writeDoubleLE(v, 8 * i));
  return { dtype: "DATA_TYPE_FLOAT64", shape: [values.length], data };
}

// --- A scene: a 12 x 5 x 5 cm box on a table, seen by a camera 0.7 m away -----------------------
function mulberry32(seed) {
  return () => {
    seed = (seed + 0x6d2b79f5) | 0;
    let t = Math.imul(seed ^ (seed >>> 15), 1 | seed);
    t = (t + Math.imul(t ^ (t >>> 7), 61 | t)) ^ t;
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}
const random = mulberry32(0);
const uniform = (lo, hi) => lo + (hi - lo) * random();
const sub = (a, b) => a.map((v, i) => v - b[i]);
const dot = (a, b) => a.reduce((s, v, i) => s + v * b[i], 0);
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const unit = (a) => a.map((v) => v / Math.sqrt(dot(a, a)));

const cameraPosition = [0.45, -0.35, 0.45];
const forward = unit(cameraPosition.map((v) => -v));
const right = unit(cross(forward, [0, 0, 1]));
const down = cross(forward, right);
// T_world_camera, row-major; camera x right, y down, z forward (optical frame).
const cameraPose = [
  right[0], down[0], forward[0], cameraPosition[0],
  right[1], down[1], forward[1], cameraPosition[1],
  right[2], down[2], forward[2], cameraPosition[2],
  0, 0, 0, 1,
];

const half = [0.06, 0.025, 0.025];
const centre = [0, 0, 0.025];
const points = [];
const mask = [];
for (let axis = 0; axis < 3; axis++) {
  for (const sign of [-1, 1]) {
    const normal = [0, 0, 0];
    normal[axis] = sign;
    const faceCentre = centre.map((c, i) => c + sign * half[i] * normal[i]);
    if (dot(normal, sub(cameraPosition, faceCentre)) <= 0) continue; // a face the camera cannot see
    for (let n = 0; n < 1500; n++) {
      const p = centre.map((c, i) => c + uniform(-half[i], half[i]));
      p[axis] = centre[axis] + sign * half[axis];
      points.push(p);
      mask.push(true); // the box is the target
    }
  }
}
for (let n = 0; n < 12000; n++) {
  const p = [uniform(-0.3, 0.3), uniform(-0.3, 0.3), 0];
  if (Math.abs(p[0]) > half[0] || Math.abs(p[1]) > half[1]) {
    points.push(p);
    mask.push(false);
  }
}

// Move the box 20 cm along y after grasping it.
const targetTransform = [1, 0, 0, 0, 0, 1, 0, 0.2, 0, 0, 1, 0, 0, 0, 0, 1];

// --- Calls ------------------------------------------------------------------------------------
const address = process.env.GACGN_TARGET || "localhost:50051";
const readPem = (name) => (process.env[name] ? fs.readFileSync(process.env[name]) : null);
const credentials = process.env.GACGN_TLS_CA
  ? grpc.credentials.createSsl(readPem("GACGN_TLS_CA"), readPem("GACGN_TLS_KEY"), readPem("GACGN_TLS_CERT"))
  : grpc.credentials.createInsecure();
const metadata = new grpc.Metadata();
if (process.env.GACGN_TOKEN) metadata.set("authorization", `Bearer ${process.env.GACGN_TOKEN}`);
const client = new gacgn.GraspPlannerService(address, credentials, {
  "grpc.max_receive_message_length": 64 * 1024 * 1024,
  "grpc.max_send_message_length": 64 * 1024 * 1024,
});
const deadline = () => new Date(Date.now() + 30000);
const call = (method, request) =>
  new Promise((resolve, reject) =>
    client[method](request, metadata, { deadline: deadline() }, (err, reply) => (err ? reject(err) : resolve(reply))),
  );

// The pick-and-place request for a gripper preset; `extra` adds fields (e.g. the robot).
const proposeRequest = (preset, extra = {}) => ({
  points: float32Tensor(points, 3),
  target_mask: boolTensor(mask),
  points_frame: "POINTS_FRAME_WORLD",
  camera_pose: { matrix: cameraPose },
  target_transform: { matrix: targetTransform },
  gripper: { preset },
  options: { max_grasps: 10 },
  ...extra,
});

async function main() {
  for (const preset of ["panda", "robotiq_2f_140"]) {
    const reply = await call("ProposeGrasps", proposeRequest(preset));
    const widths = reply.grasps.map((g) => g.width);
    console.log(
      `${preset}: ${reply.grasps.length} grasps from ${reply.backend}, widest ${Math.max(0, ...widths).toFixed(3)} m, ` +
        `request ${reply.request_id}`,
    );
    if (reply.grasps.length === 0) continue;
    const best = reply.grasps[0];
    // Every returned grasp checked again in one call, each at its own opening.
    const check = await call("CheckCollision", {
      points: float32Tensor(points, 3),
      points_frame: "POINTS_FRAME_WORLD",
      camera_pose: { matrix: cameraPose },
      gripper: { preset },
      poses: float64PosesTensor(reply.grasps.map((g) => g.base_pose.matrix)),
      opening_widths: float64Tensor(reply.grasps.map((g) => g.opening_width)),
    });
    console.log(
      `  best grasp: score ${best.score.toFixed(2)}, width ${best.width.toFixed(3)} m, ` +
        `in collision: ${check.in_collision[0]} (${check.collision_checker}); ` +
        `${check.in_collision.filter((c) => !c).length} of ${check.in_collision.length} free at their openings`,
    );
  }

  // The same task for a Franka Panda standing 45 cm behind the box (its base link at x = -0.45 m in the world
  // frame), the Panda Hand on its flange as Franka mounts it (the preset's default): only grasps this arm can
  // execute at the start and at the goal come back, each with its joint positions (rad, reply.joint_names order).
  const reachable = await call(
    "ProposeGrasps",
    proposeRequest("panda", {
      robot: { preset: "panda", base_pose: { matrix: [1, 0, 0, -0.45, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1] } },
    }),
  );
  console.log(
    `panda on a Panda arm: ${reachable.grasps.length} reachable grasps, ` +
      `unreachable at start ${reachable.rejected.unreachable_start}, at goal ${reachable.rejected.unreachable_goal}`,
  );
  if (reachable.grasps.length > 0) {
    const q = reachable.grasps[0].grasp_joint_positions.map((v) => v.toFixed(2));
    console.log(`  best grasp: flipped ${reachable.grasps[0].flipped}, joints ${reachable.joint_names.join(",")} = ${q.join(",")}`);
  }

  // Several grippers in one call (a tool changer): `grippers` instead of `gripper`. One network pass serves them
  // all; reply.targets[0].plans holds each gripper's own grasps and summary, and best_gripper names the one to use.
  const { gripper, ...rest } = proposeRequest("panda");
  const many = await call("ProposeGrasps", {
    ...rest,
    grippers: ["panda", "panda_large", "robotiq_2f_140"].map((preset) => ({ preset })),
  });
  const answer = many.targets[0];
  for (const plan of answer.plans) {
    console.log(`  ${plan.gripper.name}: ${plan.summary.grasps_found} grasps, best score ${plan.summary.best_score.toFixed(2)}`);
  }
  console.log(`best gripper: ${answer.best_gripper_name} (index ${answer.best_gripper})`);
}

main()
  .catch((err) => {
    // Errors carry a gRPC status code and a message naming the bad field and value.
    console.error(`gRPC error ${err.code} (${grpc.status[err.code]}): ${err.details}`);
    process.exitCode = 1;
  })
  .finally(() => client.close());
