//! Helpers shared by the server's integration tests.
#![allow(clippy::unwrap_used, dead_code)]

/// A stand-in model provider: the planner always navigates front, the grounder points at the
/// lower middle of the image. Real HTTP on 127.0.0.1:0.
pub fn model_stub() -> String {
    use axum::routing::post;
    let app = axum::Router::new().route(
        "/v1/chat/completions",
        post(|axum::Json(body): axum::Json<serde_json::Value>| async move {
            let content = if body["response_format"]["json_schema"]["name"] == "vision_action" {
                r#"{"bbox_2d": [450, 500, 550, 800], "description": "floor", "decision": "NAVIGATE"}"#
            } else {
                r#"{"progress": "", "reasoning": "", "action": "navigate", "direction": "front"}"#
            };
            axum::Json(serde_json::json!({
                "choices": [{ "message": { "role": "assistant", "content": content } }],
                "usage": { "prompt_tokens": 10, "completion_tokens": 5 }
            }))
        }),
    );
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::from_std(listener).unwrap();
            axum::serve(listener, app).await.unwrap();
        });
    });
    format!("http://{addr}/v1")
}
