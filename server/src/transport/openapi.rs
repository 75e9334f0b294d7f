//! The OpenAPI 3.1 description of the HTTP mirror. Bodies are the `lavira.v1` messages in
//! proto3 JSON form (field names as in the .proto, enums by name, bytes as base64).
use serde_json::{Value, json};

fn error_responses() -> Value {
    let err = json!({ "$ref": "#/components/responses/Error" });
    json!({
        "400": err, "401": err, "403": err, "404": err,
        "409": err, "429": err, "503": err
    })
}

fn op(summary: &str, request: Option<&str>, response: &str, params: Value) -> Value {
    let mut responses = error_responses();
    let content = if response == "png" || response == "jpeg" {
        json!({ format!("image/{response}"): { "schema": { "type": "string", "format": "binary" } } })
    } else {
        json!({ "application/json": { "schema": { "$ref": format!("#/components/schemas/{response}") } } })
    };
    responses["200"] = json!({ "description": "OK", "content": content });
    let mut o = json!({
        "summary": summary,
        "security": [{ "bearer": [] }],
        "parameters": params,
        "responses": responses,
    });
    if let Some(req) = request {
        o["requestBody"] = json!({
            "required": true,
            "content": { "application/json": { "schema": { "$ref": format!("#/components/schemas/{req}") } } }
        });
    }
    o
}

fn id_param() -> Value {
    json!([{ "name": "id", "in": "path", "required": true, "schema": { "type": "string" } }])
}

fn object(description: &str) -> Value {
    json!({
        "type": "object",
        "description": description,
        "additionalProperties": true
    })
}

pub fn document() -> Value {
    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "LaViRA navigation service",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "JSON mirror of the gRPC service lavira.v1.Navigation. Message fields, units and defaults are documented in proto/lavira/v1/navigation.proto. World frame: REP 103 (x forward, y left, z up), metres and radians."
        },
        "components": {
            "securitySchemes": { "bearer": { "type": "http", "scheme": "bearer" } },
            "responses": {
                "Error": {
                    "description": "An error; `field` names the offending field for 400s.",
                    "content": { "application/json": { "schema": { "$ref": "#/components/schemas/Error" } } }
                }
            },
            "schemas": {
                "Error": {
                    "type": "object",
                    "required": ["error"],
                    "properties": { "error": {
                        "type": "object",
                        "required": ["code", "message"],
                        "properties": {
                            "code": { "type": "string", "enum": ["INVALID_ARGUMENT", "NOT_FOUND", "UNAUTHENTICATED", "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION", "UNAVAILABLE", "INTERNAL"] },
                            "message": { "type": "string" },
                            "field": { "type": ["string", "null"] }
                        }
                    } }
                },
                "CreateEpisodeRequest": {
                    "type": "object",
                    "required": ["instruction"],
                    "properties": {
                        "instruction": { "type": "string", "minLength": 1, "maxLength": 16384 },
                        "rig": object("lavira.v1.CameraRig: views[] with name, width, height, fx, fy, cx, cy or hfov_deg, mount_height_m, yaw_offset_rad, pitch_rad, depth_semantics, min_depth_m, max_depth_m"),
                        "robot": object("lavira.v1.RobotBody: radius_m (0.18), camera_height_m (0.88)"),
                        "command": object("lavira.v1.CommandSpec: form COMMAND_FORM_DISCRETE | _VELOCITY | _WAYPOINTS | _PRIMITIVE and its parameters"),
                        "profiles": object("lavira.v1.StageProfiles: language_action, vision_action profile names"),
                        "budget": object("lavira.v1.Budget: max_cost_usd, max_tokens"),
                        "ground_truth": object("lavira.v1.GroundTruth: goal, reference_path, geodesic_start_distance_m"),
                        "limits": object("lavira.v1.EpisodeLimits: max_decisions, max_steps, max_wall_time_s"),
                        "ablation": object("lavira.v1.Ablation: the paper's Table III switches"),
                        "cache_mode": { "type": "string" },
                        "labels": { "type": "object", "additionalProperties": { "type": "string" } },
                        "model_user": { "type": "string", "maxLength": 1024, "description": "the `user` of the episode's model calls; default: the episode id" },
                        "keep_decision_images": { "type": "boolean", "description": "keep the images each model stage was sent; default: the server's `[episode_defaults] keep_decision_images` (true)" }
                    }
                },
                "Episode": object("lavira.v1.Episode: id, tenant_id, status, end_reason, config (defaults resolved), created_at_unix_s, updated_at_unix_s, steps, decisions, observations, last_pose, path_length_m"),
                "ListEpisodesResponse": {
                    "type": "object",
                    "properties": {
                        "episodes": { "type": "array", "items": { "$ref": "#/components/schemas/Episode" } },
                        "next_page_token": { "type": "string" }
                    }
                },
                "ObserveRequest": object("lavira.v1.ObserveRequest: pose {x, y, yaw}, timestamp_s, views[] {name, rgb, depth} with images {encoding, width, height, data (base64)}, sequence"),
                "ObserveResponse": object("lavira.v1.ObserveResponse: command {kind, discrete | velocity | waypoints | primitive, reason}, decision, status, step, sequence"),
                "Trace": object("lavira.v1.Trace: episode_id, kept_views[] {decision_index, name, stage, width, height, bytes}, decisions[] {index, time_unix_s, action DECISION_ACTION_NAVIGATE | _BACKTRACK | _STOP, direction, …, usage[] {stage STAGE_LANGUAGE_ACTION | STAGE_VISION_ACTION, cost_usd (absent when unknown), …}}"),
                "UsageReport": object("lavira.v1.UsageReport: tenant_id, episode_id, totals, groups[] (keys stage=, model=, profile=, episode=, day=YYYY-MM-DD in UTC)"),
                "BudgetReport": object("lavira.v1.BudgetReport: tenant_id, budgets[] {name daily_usd | daily_tokens | total_usd | total_tokens, limit, spent, left}")
            }
        },
        "paths": {
            "/healthz": { "get": { "summary": "Liveness", "security": [], "responses": { "200": { "description": "alive" } } } },
            "/readyz": { "get": { "summary": "Readiness (the store answers)", "security": [], "responses": { "200": { "description": "ready" }, "503": { "description": "not ready" } } } },
            "/v1/episodes": {
                "post": op("Create an episode", Some("CreateEpisodeRequest"), "Episode", json!([])),
                "get": op("List the tenant's episodes, newest first", None, "ListEpisodesResponse", json!([
                    { "name": "page_size", "in": "query", "schema": { "type": "integer", "minimum": 1, "maximum": 500 } },
                    { "name": "page_token", "in": "query", "schema": { "type": "string" } }
                ]))
            },
            "/v1/episodes/{id}": { "get": op("Get an episode", None, "Episode", id_param()) },
            "/v1/episodes/{id}/observations": { "post": op("Upload one posed observation; returns the command to execute", Some("ObserveRequest"), "ObserveResponse", id_param()) },
            "/v1/episodes/{id}/end": { "post": op("End an episode", None, "Episode", id_param()) },
            "/v1/episodes/{id}/trace": { "get": op("The episode's decisions", None, "Trace", id_param()) },
            "/v1/episodes/{id}/map.png": { "get": op("The episode's map as a PNG", None, "png", id_param()) },
            "/v1/episodes/{id}/decisions/{index}/views/{name}.jpg": { "get": op("One image a model stage was sent for a decision (the trace's kept_views lists them)", None, "jpeg", json!([
                { "name": "id", "in": "path", "required": true, "schema": { "type": "string" } },
                { "name": "index", "in": "path", "required": true, "schema": { "type": "integer", "minimum": 0 } },
                { "name": "name", "in": "path", "required": true, "schema": { "type": "string" }, "description": "front, left, right, back or grounding" }
            ])) },
            "/v1/budgets": { "get": op("The tenant's budgets and what is left of them", None, "BudgetReport", json!([])) },
            "/v1/usage": { "get": op("Token and cost totals", None, "UsageReport", json!([
                { "name": "episode_id", "in": "query", "schema": { "type": "string" } },
                { "name": "tenant_id", "in": "query", "description": "admins only", "schema": { "type": "string" } },
                { "name": "since_unix_s", "in": "query", "description": "seconds since the Unix epoch, inclusive; 0 or absent: unbounded", "schema": { "type": "number" } },
                { "name": "until_unix_s", "in": "query", "description": "seconds since the Unix epoch, exclusive; 0 or absent: unbounded", "schema": { "type": "number" } }
            ])) }
        }
    })
}
