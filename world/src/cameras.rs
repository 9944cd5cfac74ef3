//! The four cameras the world renders: the scene's cameras under ALOHA's names, in the order
//! the policy takes them (`runtime::observe::ALOHA_CAMERA_NAMES`).

/// (scene camera, ALOHA name), in the policy's order.
pub const CAMERAS: [(&str, &str); 4] = [
    ("top", "cam_high"),
    ("angle", "cam_low"),
    ("left_wrist", "cam_left_wrist"),
    ("right_wrist", "cam_right_wrist"),
];

/// The scene cameras, in the policy's order.
pub fn scene_names() -> [&'static str; 4] {
    CAMERAS.map(|(scene, _)| scene)
}

/// The ALOHA names, in the policy's order.
pub fn aloha_names() -> [&'static str; 4] {
    CAMERAS.map(|(_, aloha)| aloha)
}
