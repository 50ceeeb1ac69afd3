"""What tests share: live servers, fake boards, the board contract, the browser, vision
scenes. Imported one way: ``from tests.helpers.<module> import ...``."""
